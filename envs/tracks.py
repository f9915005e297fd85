"""Race tracks from files: the track file format, its checks, the built-in tracks, and their Course.

A track file is TOML (or JSON with the same keys). Units: metres, degrees, m/s.

    name = "my_track"
    laps = 1                      # optional, default 1; the gates are raced `laps` times in order
    [start]
    pos = [0.0, -8.0, 2.5]        # drone start, m
    yaw_deg = 0.0                 # initial heading, degrees from +x (counter-clockwise)
    [noise]                       # optional; per-reset randomization when training on the track
    pos_xy_m = 0.2                # gate centre x and y, uniform +- m
    pos_z_m = 0.1                 # gate centre z, uniform +- m
    yaw_deg = 5.0                 # gate yaw, uniform +- degrees
    size_m = 0.0                  # gate aperture side, uniform +- m
    start_m = 0.2                 # drone start position, uniform +- m per axis
    heading_deg = 5.0             # drone start heading, uniform +- degrees
    wind_mps = 1.0                # limit on mean wind plus gusts, m/s
    [[gates]]                     # in racing order, at least one
    pos = [8.0, 0.0, 2.5]         # centre of the aperture, m
    yaw_deg = 90.0                # direction of flight through the gate, degrees from +x
    size_m = 1.2                  # square aperture side, m

Checks (each failure is one `TrackError` line naming the file, the key or gate, the problem):
unknown or missing keys, wrong types, non-finite numbers; laps >= 1; gate size in
GATE_SIZE_RANGE_M; at most MAX_RACE_GATES gates in the whole race (gates x laps); every gate
frame, widened by the position noise, inside the flight area (|x|, |y| <= FLIGHT_AREA_XY_M, frame
bottom >= 0 m so the aperture clears the floor, frame top <= FLIGHT_AREA_Z_M), the start inside
it at >= MIN_START_Z_M; no two gates overlapping (centres closer than the sum of their half
sizes, or the frames' outer boxes intersecting); the start not inside a gate (closer to its
centre than its size); noise within NOISE_LIMITS. Noise may still move gates into each other on
a reset; only the nominal layout is checked for overlaps.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import math
import pathlib
import sys
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from icarus_jax.envs.course import Course, MIN_GATE_Z_M, _finish, track_alpha
from icarus_jax.envs.drone import GATE_DEPTH_M, GATE_FRAME_WIDTH_M, MAX_GATES, MAX_RACE_GATES
from icarus_jax.envs.stages import StageConfig
from icarus_jax.errors import ConfigError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

FLIGHT_AREA_XY_M = 100.0  # every gate frame and the start within |x|, |y| <= this
FLIGHT_AREA_Z_M = 30.0  # ... and below this height
MIN_START_Z_M = MIN_GATE_Z_M  # the drone starts at least this high
GATE_SIZE_RANGE_M = (0.5, 3.0)  # aperture side
NOISE_LIMITS = {  # [noise] key -> largest allowed value (all >= 0)
    "pos_xy_m": 3.0, "pos_z_m": 2.0, "yaw_deg": 90.0, "size_m": 1.0,
    "start_m": 3.0, "heading_deg": 180.0, "wind_mps": 15.0,
}
_finish_jit = jax.jit(_finish)  # one compile instead of a dispatch per small op
TRACK_DIR = pathlib.Path(__file__).parent / "track_files"
BUILTIN_TRACKS = ("track_alpha", "figure8", "split_s", "slalom_tight")


class TrackError(ValueError):
    """A track file or track value that cannot be raced; the message is one line."""


@dataclasses.dataclass(frozen=True)
class Gate:
    pos: tuple[float, float, float]  # aperture centre, world frame, m
    yaw_deg: float  # direction of travel through the gate, degrees from +x
    size_m: float  # square aperture side, m


@dataclasses.dataclass(frozen=True)
class TrackNoise:
    """Per-reset randomization for training on a track (uniform +- each value; see NOISE_LIMITS)."""

    pos_xy_m: float = 0.0
    pos_z_m: float = 0.0
    yaw_deg: float = 0.0
    size_m: float = 0.0
    start_m: float = 0.0
    heading_deg: float = 0.0
    wind_mps: float = 0.0

    def as_stage_fields(self) -> dict[str, float]:
        """The same noise under StageConfig's field names."""
        return {"pos_noise_xy": self.pos_xy_m, "pos_noise_z": self.pos_z_m,
                "yaw_noise_deg": self.yaw_deg, "size_noise": self.size_m,
                "start_noise_m": self.start_m, "heading_noise_deg": self.heading_deg,
                "wind_max_mps": self.wind_mps}


@dataclasses.dataclass(frozen=True)
class Track:
    """One checked track on the host: build it with `load_track` or `parse_track`."""

    name: str
    gates: tuple[Gate, ...]  # one lap, in racing order
    start_pos: tuple[float, float, float]
    start_yaw_deg: float
    laps: int = 1
    noise: TrackNoise = TrackNoise()
    source: str = "<track>"  # the file (or built-in name) it came from, for messages

    @property
    def n_race_gates(self) -> int:
        return len(self.gates) * self.laps

    def with_laps(self, laps: int) -> "Track":
        """The same track raced `laps` times (checked, like a file's `laps`)."""
        track = dataclasses.replace(self, laps=laps)
        check_track(track)
        return track

    def race_gates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The race's gate sequence, laps unrolled: pos (N, 3) m, yaw (N,) rad, size (N,) m."""
        pos = np.array([g.pos for g in self.gates], np.float64)
        yaw = np.deg2rad([g.yaw_deg for g in self.gates])
        size = np.array([g.size_m for g in self.gates], np.float64)
        return np.tile(pos, (self.laps, 1)), np.tile(yaw, self.laps), np.tile(size, self.laps)

    def lap_length_m(self) -> float:
        """Length of the straight-line path start -> gate 1 -> ... -> last gate (the first lap)."""
        points = np.array([self.start_pos] + [g.pos for g in self.gates])
        return float(np.sum(np.linalg.norm(np.diff(points, axis=0), axis=1)))


def to_course(track: Track, max_gates: int = MAX_GATES) -> Course:
    """The race as an envs.course.Course: gates (laps unrolled) padded to `max_gates`, the rest parked.

    Track Alpha is defined once, by `envs.course.track_alpha()` (the seed's circle): a track whose
    gates and start are Track Alpha's (`is_track_alpha`, the built-in file among them) gets that
    course's float32 numbers exactly, so every way of naming the benchmark races one course.
    """
    pos, yaw, size = track.race_gates()
    start_pos, start_yaw = track.start_pos, math.radians(track.start_yaw_deg)
    n = len(yaw)
    if n > max_gates:
        raise TrackError(f"{track.source}: {n} gates in the race ({len(track.gates)} x {track.laps} laps); "
                         f"this run holds at most {max_gates}")
    if is_track_alpha(track):
        alpha = _track_alpha_numbers()
        pos, yaw, size = (np.asarray(x)[:n] for x in (alpha.pos, alpha.yaw, alpha.size))
        start_pos, start_yaw = np.asarray(alpha.start_pos), np.asarray(alpha.start_yaw)
    pad = max_gates - n
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return _finish_jit(f32(np.pad(pos, ((0, pad), (0, 0)))), f32(np.pad(yaw, (0, pad))),
                       f32(np.pad(size, (0, pad), constant_values=1.0)), n, f32(start_pos), f32(start_yaw))


@functools.lru_cache(maxsize=1)
def _track_alpha_numbers() -> Course:
    """`envs.course.track_alpha()` on the host, computed once."""
    return jax.tree_util.tree_map(np.asarray, track_alpha())


def is_track_alpha(track: Track, tol_m: float = 1e-5) -> bool:
    """Whether `track` is Track Alpha (one lap of its gates and start, within `tol_m` and 1e-6 rad)."""
    alpha = _track_alpha_numbers()
    n = int(alpha.n_gates)
    if track.laps != 1 or len(track.gates) != n:
        return False
    pos, yaw, size = track.race_gates()
    turn = lambda a, b: np.abs(np.angle(np.exp(1j * (np.asarray(a, float) - np.asarray(b, float)))))  # noqa: E731
    return bool(np.all(np.abs(pos - np.asarray(alpha.pos)[:n]) <= tol_m)
                and np.all(np.abs(size - np.asarray(alpha.size)[:n]) <= tol_m)
                and np.all(np.abs(np.subtract(track.start_pos, np.asarray(alpha.start_pos))) <= tol_m)
                and np.all(turn(yaw, np.asarray(alpha.yaw)[:n]) <= 1e-6)
                and turn(math.radians(track.start_yaw_deg), float(alpha.start_yaw)) <= 1e-6)


def track_hash(track: Track) -> str:
    """A short sha256 of what defines the race (gates, start, laps; not the name or noise)."""
    spec = {"gates": [dataclasses.astuple(g) for g in track.gates], "start": list(track.start_pos),
            "start_yaw_deg": track.start_yaw_deg, "laps": track.laps}
    text = json.dumps(spec, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def track_stage(track: Track, base: StageConfig, noise: TrackNoise | None = None) -> StageConfig:
    """A curriculum stage that races `track` (layout "track"): `base`'s promotion, smoothing and
    reward settings and dynamics randomization, the race's gate count, and the track's per-reset
    noise (or `noise`).

    The env that runs it must be built with the track (`make_env(..., track=track)`); the stage's
    own layout numbers (spacing, height, gate_size) are unused by that layout."""
    fields = (track.noise if noise is None else noise).as_stage_fields()
    return dataclasses.replace(base, n_gates=track.n_race_gates, layout="track", **fields)


def with_track_stage(stages: tuple[StageConfig, ...], track: Track) -> tuple[StageConfig, ...]:
    """A curriculum that ends on `track`: `stages`, then a stage racing it with its per-reset noise
    (promotion, smoothing and reward settings of the last of `stages`)."""
    return tuple(stages) + (track_stage(track, stages[-1]),)


def training_track(config: Any) -> Track | None:
    """The track a TrainConfig trains for (`config.track`, a built-in name or a file; None for
    ""), its file's problems as one ConfigError line naming the field."""
    if not config.track:
        return None
    try:
        return load_track(config.track)
    except TrackError as err:
        raise ConfigError(f"track={config.track!r}: {err}") from None


def track_file_digest(name_or_path: str) -> str | None:
    """A digest of the track file a config names (None for no track or a built-in one, which is
    package data): a training program closes over the file's gates."""
    text = str(name_or_path)
    if not text or text in BUILTIN_TRACKS:
        return None
    try:
        return hashlib.sha256(pathlib.Path(text).read_bytes()).hexdigest()
    except OSError:
        return None


# -- reading ---------------------------------------------------------------------------------

def load_track(name_or_path: str | pathlib.Path) -> Track:
    """A built-in track by name (BUILTIN_TRACKS), or a .toml / .json track file."""
    text = str(name_or_path)
    if text in BUILTIN_TRACKS:
        path = TRACK_DIR / f"{text}.toml"
    else:
        path = pathlib.Path(text)
        if not path.is_file():
            raise TrackError(f"{text}: neither a built-in track ({', '.join(BUILTIN_TRACKS)}) nor a file")
    if path.suffix not in (".toml", ".json"):
        raise TrackError(f"{path}: a track file ends in .toml or .json")
    try:
        raw = path.read_bytes()
        data = tomllib.loads(raw.decode()) if path.suffix == ".toml" else json.loads(raw)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError, json.JSONDecodeError) as e:
        raise TrackError(f"{path}: not valid {path.suffix[1:].upper()}: {str(e).splitlines()[0]}") from None
    return parse_track(data, source=text if text in BUILTIN_TRACKS else str(path))


def parse_track(data: Any, source: str = "<track>") -> Track:
    """A checked Track from the parsed contents of a track file."""
    top = _table(data, source, "track", required=("name", "start", "gates"), optional=("laps", "noise"))
    name = _get(top, "name", str, source)
    laps = _get(top, "laps", int, source, default=1)
    start = _table(top["start"], source, "start", required=("pos", "yaw_deg"))
    noise_table = _table(top.get("noise", {}), source, "noise", optional=tuple(NOISE_LIMITS))
    noise = TrackNoise(**{k: _get(noise_table, k, float, source, "noise.") for k in noise_table})
    gate_list = top["gates"]
    if not isinstance(gate_list, list) or not gate_list:
        raise TrackError(f"{source}: gates: a non-empty list of gate tables ([[gates]])")
    gates = []
    for i, g in enumerate(gate_list):
        where = f"gate {i + 1}"
        g = _table(g, source, where, required=("pos", "yaw_deg", "size_m"))
        gates.append(Gate(pos=_vec3(g["pos"], source, f"{where}: pos"),
                          yaw_deg=_get(g, "yaw_deg", float, source, f"{where}: "),
                          size_m=_get(g, "size_m", float, source, f"{where}: ")))
    track = Track(name=name, gates=tuple(gates), laps=laps, noise=noise, source=source,
                  start_pos=_vec3(start["pos"], source, "start.pos"),
                  start_yaw_deg=_get(start, "yaw_deg", float, source, "start."))
    check_track(track)
    return track


def _table(value, source, where, required=(), optional=()) -> dict:
    if not isinstance(value, dict):
        raise TrackError(f"{source}: {where}: must be a table of keys")
    unknown = sorted(set(value) - set(required) - set(optional))
    if unknown:
        raise TrackError(f"{source}: {where}: unknown key {unknown[0]!r} "
                         f"(allowed: {', '.join(required + optional)})")
    missing = [k for k in required if k not in value]
    if missing:
        raise TrackError(f"{source}: {where}: missing key {missing[0]!r}")
    return value


def _get(table, key, kind, source, prefix="", default=None):
    value = table.get(key, default)
    if kind is str and isinstance(value, str) and value:
        return value
    if kind is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if kind is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        if math.isfinite(value):
            return float(value)
    wanted = {str: "a non-empty string", int: "an integer", float: "a finite number"}[kind]
    raise TrackError(f"{source}: {prefix}{key}: {value!r} is not {wanted}")


def _vec3(value, source, where) -> tuple[float, float, float]:
    ok = (isinstance(value, list) and len(value) == 3
          and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value))
    if not ok:
        raise TrackError(f"{source}: {where}: {value!r} is not [x, y, z] in metres")
    return tuple(float(v) for v in value)


# -- checking --------------------------------------------------------------------------------

def check_track(track: Track) -> None:
    """Raise TrackError (one line) for a track that cannot be raced; see the module docstring."""
    src, noise = track.source, track.noise
    if track.laps < 1:
        raise TrackError(f"{src}: laps: {track.laps} must be >= 1")
    if track.n_race_gates > MAX_RACE_GATES:
        raise TrackError(f"{src}: {len(track.gates)} gates x {track.laps} laps = {track.n_race_gates} "
                         f"gates in the race, more than {MAX_RACE_GATES}")
    for key, limit in NOISE_LIMITS.items():
        value = getattr(noise, key)
        if not 0.0 <= value <= limit:
            raise TrackError(f"{src}: noise.{key}: {value:g} must be in [0, {limit:g}]")
    lo_size, hi_size = GATE_SIZE_RANGE_M
    for i, g in enumerate(track.gates):
        where = f"{src}: gate {i + 1}"
        if not lo_size <= g.size_m <= hi_size:
            raise TrackError(f"{where}: size_m {g.size_m:g} is outside [{lo_size:g}, {hi_size:g}] m")
        if g.size_m - noise.size_m < lo_size:
            raise TrackError(f"{where}: size_m {g.size_m:g} less noise.size_m {noise.size_m:g} "
                             f"is below {lo_size:g} m")
        # The frame's outer half side, widened by how far noise can move the centre.
        half = (g.size_m + noise.size_m) / 2.0 + GATE_FRAME_WIDTH_M
        x, y, z = g.pos
        if max(abs(x), abs(y)) + half + noise.pos_xy_m > FLIGHT_AREA_XY_M:
            raise TrackError(f"{where}: pos {list(g.pos)} puts the frame outside the flight area "
                             f"|x|, |y| <= {FLIGHT_AREA_XY_M:g} m")
        if z - half - noise.pos_z_m < 0.0:
            raise TrackError(f"{where}: pos z {z:g} m puts the frame under the floor (its bottom, "
                             f"noise included, at {z - half - noise.pos_z_m:.2f} m < 0)")
        if z + half + noise.pos_z_m > FLIGHT_AREA_Z_M:
            raise TrackError(f"{where}: pos z {z:g} m puts the frame above the flight area "
                             f"(z <= {FLIGHT_AREA_Z_M:g} m)")
    sx, sy, sz = track.start_pos
    if (max(abs(sx), abs(sy)) + noise.start_m > FLIGHT_AREA_XY_M
            or not MIN_START_Z_M <= sz - noise.start_m <= sz + noise.start_m <= FLIGHT_AREA_Z_M):
        raise TrackError(f"{src}: start.pos {list(track.start_pos)} (noise included) is outside the flight "
                         f"area |x|, |y| <= {FLIGHT_AREA_XY_M:g} m, {MIN_START_Z_M:g} <= z <= {FLIGHT_AREA_Z_M:g} m")
    for i, g in enumerate(track.gates):
        d = math.dist(track.start_pos, g.pos)
        if d < g.size_m:
            raise TrackError(f"{src}: start.pos is {d:.2f} m from gate {i + 1}, inside its size {g.size_m:g} m")
        for j in range(i + 1, len(track.gates)):
            problem = _overlap(g, track.gates[j])
            if problem:
                raise TrackError(f"{src}: gates {i + 1} and {j + 1} overlap: {problem}")


def _overlap(a: Gate, b: Gate) -> str:
    """Why two gates overlap ('' if they do not). Frames are taken as solid boxes of their outer size."""
    d = math.dist(a.pos, b.pos)
    if d < (a.size_m + b.size_m) / 2.0:
        return f"centres {d:.2f} m apart, less than their half sizes {(a.size_m + b.size_m) / 2:.2f} m"
    half_a, half_b = a.size_m / 2 + GATE_FRAME_WIDTH_M, b.size_m / 2 + GATE_FRAME_WIDTH_M
    if abs(a.pos[2] - b.pos[2]) > half_a + half_b:
        return ""
    # Both boxes are upright, so they intersect iff their footprints do (separating axes in x-y:
    # each box's forward and sideways axes) and their height ranges do (checked above).
    rel = np.subtract(b.pos[:2], a.pos[:2])
    boxes = []
    for g, half in ((a, half_a), (b, half_b)):
        yaw = math.radians(g.yaw_deg)
        fwd, side = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
        boxes.append((fwd, side, GATE_DEPTH_M / 2, half))
    for axis in (boxes[0][0], boxes[0][1], boxes[1][0], boxes[1][1]):
        reach = sum(depth * abs(fwd @ axis) + half * abs(side @ axis) for fwd, side, depth, half in boxes)
        if abs(rel @ axis) > reach:
            return ""
    return "their frames intersect"
