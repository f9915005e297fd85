"""Gate courses: drawing a fresh course per reset, Track Alpha, and the exact gate geometry.

Courses are padded to a `max_gates` chosen when the env is built (MAX_GATES = 10 for the default
curriculum, more for long tracks and multi-lap races): every array's length is that static shape.
A gate is a square aperture of side `size` in its local y-z plane; its local +x axis (yaw about
world z) is the direction of travel, so the approach side is local x < 0. Passage and crashes are
decided geometrically in the gate's frame, never by MJX contacts.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from icarus_jax.envs.draws import course_numbers
from icarus_jax.envs.drone import FLOOR_CLEARANCE_M, GATE_DEPTH_M, GATE_FRAME_WIDTH_M, MAX_GATES
from icarus_jax.envs.stages import Layout, StageTable

MIN_GATE_Z_M = 0.5  # the seed clamps noisy gate centres above this
BOUNDS_MARGIN_M = 6.0  # how far beyond the course's box the drone may stray
CEILING_MARGIN_M = 6.0
PARKED_Z_M = -10.0  # unused gate slots are parked under the floor
# Track Alpha: the fixed evaluation course of the seed's harness.
TRACK_ALPHA_N_GATES = 10
TRACK_ALPHA_RADIUS_M = 8.0
TRACK_ALPHA_HEIGHT_M = 2.5
TRACK_ALPHA_GATE_SIZE_M = 1.2


@struct.dataclass
class Course:
    """One course padded to `max_gates` gates (the arrays' length); slots >= n_gates are parked."""

    pos: jax.Array  # (max_gates, 3) gate centres, world frame, m
    yaw: jax.Array  # (max_gates,) direction of travel through each gate, rad
    size: jax.Array  # (max_gates,) aperture side, m
    n_gates: jax.Array  # () int32
    start_pos: jax.Array  # (3,) drone start, m
    start_yaw: jax.Array  # () drone start heading, rad
    bounds_lo: jax.Array  # (3,) the drone must stay inside [lo, hi]
    bounds_hi: jax.Array  # (3,)

    @property
    def max_gates(self) -> int:
        """The padded gate count: a static shape, not data (one unbatched course)."""
        return self.yaw.shape[-1]

    @property
    def mask(self) -> jax.Array:
        """(max_gates,) True for the gates that are part of the course."""
        return jnp.arange(self.max_gates) < self.n_gates


def _finish(pos, yaw, size, n_gates, start_pos, start_yaw) -> Course:
    mask = jnp.arange(yaw.shape[-1]) < n_gates
    pos = jnp.where(mask[:, None], pos, jnp.array([0.0, 0.0, PARKED_Z_M]))
    big = 1e6
    lo = jnp.minimum(jnp.min(jnp.where(mask[:, None], pos, big), 0), start_pos)
    hi = jnp.maximum(jnp.max(jnp.where(mask[:, None], pos, -big), 0), start_pos)
    lo = lo - BOUNDS_MARGIN_M
    hi = hi + jnp.array([BOUNDS_MARGIN_M, BOUNDS_MARGIN_M, CEILING_MARGIN_M])
    return Course(pos=pos, yaw=yaw, size=size, n_gates=jnp.asarray(n_gates, jnp.int32),
                  start_pos=start_pos, start_yaw=jnp.asarray(start_yaw, jnp.float32),
                  bounds_lo=lo, bounds_hi=hi)


def _circle(n_gates, radius, height, max_gates: int = MAX_GATES):
    """Gates evenly spaced counter-clockwise on a circle about the origin, each facing along it.

    The start sits on the circle half a gate gap before gate 0, heading along the circle.
    """
    i = jnp.arange(max_gates)
    theta = 2 * jnp.pi * i / n_gates
    pos = jnp.stack([radius * jnp.cos(theta), radius * jnp.sin(theta), jnp.full(max_gates, height)], -1)
    yaw = theta + jnp.pi / 2
    a0 = -jnp.pi / n_gates
    start = jnp.array([radius * jnp.cos(a0), radius * jnp.sin(a0), height])
    return pos, yaw, start, a0 + jnp.pi / 2


def track_alpha() -> Course:
    """Track Alpha: 10 gates on a circle of radius 8 m at 2.5 m, aperture 1.2 m. Fixed."""
    pos, yaw, start, start_yaw = _circle(TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M, TRACK_ALPHA_HEIGHT_M)
    size = jnp.full(MAX_GATES, TRACK_ALPHA_GATE_SIZE_M)
    return _finish(pos, yaw, size, TRACK_ALPHA_N_GATES, start, start_yaw)


def build_gates(stage: StageTable, key: jax.Array, max_gates: int = MAX_GATES,
                track: Course | None = None, track_lap_gates: int = 1, draws: str = "block") -> Course:
    """Draw a fresh course for one stage row (`StageTable.at(i)`), with the seed's IID noise.

    Every layout is computed and the stage's is selected, so the layout is data, not a branch.
    `track` (a Course of `max_gates` slots, e.g. `envs.tracks.to_course`) is what the "track"
    layout draws: its gates, start and heading with the stage's noise on top. A multi-lap race
    repeats one lap of `track_lap_gates` gates, and a gate keeps its noise in every lap (it is
    one physical gate). Without a track (the default curriculum) that layout is not compiled.
    `draws` says how the key becomes the course's random numbers (`envs.draws`): "block" (one
    draw) or "harness_1_0" (the evaluation harness's, number by number).
    """
    u = course_numbers(key, stage, max_gates, draws)
    i = jnp.arange(max_gates, dtype=jnp.float32)
    n = stage.n_gates
    zeros = jnp.zeros(max_gates)
    height = jnp.full(max_gates, stage.height)
    # straight: along +x; slalom: alternating y offsets; both face +x.
    straight = jnp.stack([stage.spacing * (i + 1), zeros, height], -1)
    slalom = straight.at[:, 1].set(stage.lateral_m * jnp.where(i % 2 == 0, 1.0, -1.0))
    # random: a walk of `spacing` steps turning up to `max_turn_deg` per gate about the course's
    # mean turn, drawn once per course within +-`turn_bias_deg` (arcs and circles both ways).
    # With `turn_flip` the mean turn changes sign at a random gate (2 .. n-2) of that share of
    # courses: S-bends, and where the turns are sharp, a path that crosses itself (a figure-8).
    # `spacing_noise` varies each step's length and `climb_m` walks the altitude too, within
    # [1 m, 2 x height - 1 m] (the nominal height in the middle of the band).
    flipped = u["flipped"] & (i >= u["flip_at"])
    turns = u["turn"] + u["bias"] * stage.turn_bias_deg * jnp.pi / 180 * jnp.where(flipped, -1.0, 1.0)
    heading = jnp.cumsum(turns.at[0].set(turns[0] * 0.5))
    step_len = stage.spacing * (1.0 + stage.spacing_noise * u["spacing"])
    steps = step_len[:, None] * jnp.stack([jnp.cos(heading), jnp.sin(heading), zeros], -1)
    walk = jnp.cumsum(steps, axis=0) + jnp.array([0.0, 0.0, 1.0]) * stage.height
    climbs = stage.climb_m * u["climb"]
    climbed = jnp.clip(stage.height + jnp.cumsum(climbs), 1.0, 2.0 * stage.height - 1.0)
    walk = walk.at[:, 2].set(jnp.where(stage.climb_m > 0, climbed, walk[:, 2]))
    # circle: Track Alpha's family, radius chosen so neighbouring gates are `spacing` apart.
    radius = stage.spacing / (2 * jnp.sin(jnp.pi / n))
    c_pos, c_yaw, c_start, c_start_yaw = _circle(n, radius, stage.height, max_gates)

    layout = stage.layout
    pos = jnp.select(
        [layout == Layout.STRAIGHT, layout == Layout.SLALOM, layout == Layout.RANDOM],
        [straight, slalom, walk], c_pos)
    yaw = jnp.select([layout == Layout.RANDOM, layout == Layout.CIRCLE], [heading, c_yaw], zeros)
    size = jnp.full(max_gates, stage.gate_size)
    is_circle = layout == Layout.CIRCLE
    start_pos = jnp.where(is_circle, c_start, jnp.array([0.0, 0.0, 1.0]) * stage.height)

    noise, yaw_noise, size_noise = u["noise"], u["yaw"], u["size"]
    if track is not None:  # settled when building: the default curriculum compiles none of this
        is_track = layout == Layout.TRACK
        pos = jnp.where(is_track, track.pos, pos)
        yaw = jnp.where(is_track, track.yaw, yaw)
        size = jnp.where(is_track, track.size, size)
        start_pos = jnp.where(is_track, track.start_pos, start_pos)
        # every lap's copy of a gate moves with the same draw (for one lap this is the identity)
        gate_of_lap = jnp.where(is_track, jnp.arange(max_gates) % track_lap_gates, jnp.arange(max_gates))
        noise, yaw_noise, size_noise = noise[gate_of_lap], yaw_noise[gate_of_lap], size_noise[gate_of_lap]

    pos = pos + noise * jnp.stack([stage.pos_noise_xy, stage.pos_noise_xy, stage.pos_noise_z])
    pos = pos.at[:, 2].set(jnp.maximum(pos[:, 2], MIN_GATE_Z_M))
    yaw = yaw + yaw_noise * stage.yaw_noise_rad
    size = size + size_noise * stage.size_noise

    start_pos = start_pos + u["start"] * stage.start_noise_m
    start_pos = start_pos.at[2].set(jnp.maximum(start_pos[2], MIN_GATE_Z_M))
    to_first = pos[0] - start_pos
    # Facing gate 1; on a circle, along the circle as Track Alpha starts (9 degrees off gate 1 for
    # 10 gates), so that a circle stage with Track Alpha's numbers draws exactly Track Alpha; on a
    # track, its file's heading.
    start_yaw = jnp.where(is_circle, c_start_yaw, jnp.arctan2(to_first[1], to_first[0]))
    if track is not None:
        start_yaw = jnp.where(layout == Layout.TRACK, track.start_yaw, start_yaw)
    start_yaw = start_yaw + u["heading"] * stage.heading_noise_rad
    return _finish(pos, yaw, size, n, start_pos, start_yaw)


def to_gate_frame(point: jax.Array, gate_pos: jax.Array, gate_yaw: jax.Array) -> jax.Array:
    """A world point (3,) in a gate's local frame: x along the direction of travel."""
    rel = point - gate_pos
    c, s = jnp.cos(gate_yaw), jnp.sin(gate_yaw)
    return jnp.stack([c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1], rel[2]])


def vector_to_gate_frame(vec: jax.Array, gate_yaw: jax.Array) -> jax.Array:
    """A world vector (3,) in a gate's local axes."""
    c, s = jnp.cos(gate_yaw), jnp.sin(gate_yaw)
    return jnp.stack([c * vec[0] + s * vec[1], -s * vec[0] + c * vec[1], vec[2]])


def below_floor(z_m, radius_m: float):
    """True where a body of radius `radius_m` centred at height `z_m` reaches the floor's clearance.

    Works on jax and NumPy arrays alike (the harness names crash causes with it on the host).
    """
    return z_m - radius_m < FLOOR_CLEARANCE_M


def _frame_bars(gate_size: jax.Array) -> list[tuple[tuple, tuple]]:
    """A gate's four bars in its frame: (centre, half extents) per bar, each an (x, y, z) tuple.

    Top and bottom bars span the full outer width, the side bars the aperture's height between
    them (the render model's boxes): together exactly the ring |x| <= depth / 2,
    half <= max(|y|, |z|) <= half + width.
    """
    half, w, hd = gate_size / 2.0, GATE_FRAME_WIDTH_M, GATE_DEPTH_M / 2.0
    off = half + w / 2.0
    across = (hd, half + w, w / 2.0)  # top and bottom
    upright = (hd, w / 2.0, half)  # left and right
    return [((0.0, 0.0, off), across), ((0.0, 0.0, -off), across),
            ((0.0, off, 0.0), upright), ((0.0, -off, 0.0), upright)]


def _segment_box_distance_sq(a: tuple, b: tuple, e: tuple) -> jax.Array:
    """Exact min over t in [0, 1] of the squared distance from a + t b to the box |u_i| <= e_i.

    a, b, e: (x, y, z) tuples of arrays in the box's frame. g(t) = sum_i max(|a_i + t b_i| - e_i, 0)^2
    is convex and C1, so g' is continuous, non-decreasing and piecewise linear, with kinks only
    where a coordinate enters or leaves its slab, t = (+-e_i - a_i) / b_i. Evaluated at those six
    kinks and at 0 and 1, g' brackets its root between two candidates with no kink in between,
    where it is linear: one interpolation gives the exact minimiser. No iteration, no sort, any
    speed. Written element-wise (tuples, unrolled loops, no reductions over tiny axes), which
    XLA fuses into one loop on CPU and GPU alike.
    """
    def slope(t):  # g'(t) / 2; max(|u| - e, 0) sign(u) = max(u - e, 0) + min(u + e, 0)
        total = 0.0
        for ai, bi, ei in zip(a, b, e):
            u = ai + t * bi
            total = total + (jnp.maximum(u - ei, 0.0) + jnp.minimum(u + ei, 0.0)) * bi
        return total

    s0, s1 = slope(0.0), slope(1.0)
    t_lo, s_lo, t_hi, s_hi = 0.0, s0, 1.0, s1  # the bracket, narrowed by every kink inside it
    for ai, bi, ei in zip(a, b, e):
        moving = bi != 0.0
        safe_b = jnp.where(moving, bi, 1.0)
        for edge in (ei, -ei):
            t = jnp.where(moving, jnp.clip((edge - ai) / safe_b, 0.0, 1.0), 0.0)
            s = slope(t)
            lower = (s <= 0.0) & (t >= t_lo)
            upper = (s >= 0.0) & (t <= t_hi)
            t_lo, s_lo = jnp.where(lower, t, t_lo), jnp.where(lower, s, s_lo)
            t_hi, s_hi = jnp.where(upper, t, t_hi), jnp.where(upper, s, s_hi)
    gap = s_hi - s_lo
    root = t_lo + (t_hi - t_lo) * jnp.where(gap > 0.0, -s_lo / jnp.where(gap > 0.0, gap, 1.0), 0.0)
    # g' >= 0 at the start: the minimum is there; g' <= 0 at the end: there.
    t = jnp.where(s0 >= 0.0, 0.0, jnp.where(s1 <= 0.0, 1.0, jnp.clip(root, 0.0, 1.0)))
    total = 0.0
    for ai, bi, ei in zip(a, b, e):
        total = total + jnp.maximum(jnp.abs(ai + t * bi) - ei, 0.0) ** 2
    return total


def segment_frame_distance(p0: jax.Array, p1: jax.Array, gate_pos: jax.Array, gate_yaw: jax.Array,
                           gate_size: jax.Array) -> jax.Array:
    """Closest approach (m) of the segment p0 -> p1 to the solid gate frame (its four bars).

    Exact at any speed: a sphere swept along the segment touches the frame if and only if this is
    at most its radius.
    """
    l0 = to_gate_frame(p0, gate_pos, gate_yaw)
    l1 = to_gate_frame(p1, gate_pos, gate_yaw)
    step = tuple(l1[i] - l0[i] for i in range(3))
    d2 = None
    for centre, extent in _frame_bars(gate_size):
        bar = _segment_box_distance_sq(tuple(l0[i] - centre[i] for i in range(3)), step, extent)
        d2 = bar if d2 is None else jnp.minimum(d2, bar)
    return jnp.sqrt(d2)


def frame_distance(point: jax.Array, gate_pos: jax.Array, gate_yaw: jax.Array,
                   gate_size: jax.Array) -> jax.Array:
    """Distance (m) from a point to the solid gate frame (a square ring of bars), 0 inside it."""
    return segment_frame_distance(point, point, gate_pos, gate_yaw, gate_size)


@struct.dataclass
class Crossing:
    """What one straight segment p0 -> p1 did at one gate."""

    passed: jax.Array  # () bool: crossed the plane forward, inside the aperture less the radius
    frame_hit: jax.Array  # () bool: the sphere swept along the segment touched the frame
    wrong_way: jax.Array  # () bool: crossed the plane backwards through the aperture


def gate_crossing(p0: jax.Array, p1: jax.Array, gate_pos: jax.Array, gate_yaw: jax.Array,
                  gate_size: jax.Array, radius_m: float) -> Crossing:
    """Classify a segment against one gate: passage at the interpolated plane crossing; frame
    contact of the sphere of radius `radius_m` swept along the whole segment."""
    l0 = to_gate_frame(p0, gate_pos, gate_yaw)
    l1 = to_gate_frame(p1, gate_pos, gate_yaw)
    forward = (l0[0] < 0.0) & (l1[0] >= 0.0)
    backward = (l0[0] >= 0.0) & (l1[0] < 0.0)
    denom = jnp.where(l1[0] == l0[0], 1.0, l1[0] - l0[0])
    t = jnp.clip(-l0[0] / denom, 0.0, 1.0)
    hit = l0 + t * (l1 - l0)
    reach = jnp.maximum(jnp.abs(hit[1]), jnp.abs(hit[2]))  # square aperture: Chebyshev norm
    inside = reach <= gate_size / 2.0 - radius_m
    touched = segment_frame_distance(p0, p1, gate_pos, gate_yaw, gate_size) <= radius_m
    return Crossing(passed=forward & inside, frame_hit=touched, wrong_way=backward & inside)


@struct.dataclass
class GateEvents:
    """Outcome of one control step's motion against the whole course."""

    passed_next: jax.Array  # () bool: the next gate was passed, in order
    crashed_frame: jax.Array  # () bool: any active gate's frame was hit
    crashed_floor: jax.Array  # () bool
    out_of_bounds: jax.Array  # () bool


def course_events(course: Course, next_gate: jax.Array, p0: jax.Array, p1: jax.Array,
                  radius_m: float) -> GateEvents:
    """Gate passage (in order only) and crashes for the segment p0 -> p1 of one control step.

    The drone is a sphere of `radius_m` swept along the straight segment between two control
    steps' positions: frame hits are exact for that swept sphere at any speed. (The physics path
    inside one 20 ms step leaves its chord by at most a dt^2 / 8: 2.5 mm at 5 g, full thrust
    pointing down plus gravity.) The floor is hit when the sphere reaches FLOOR_CLEARANCE_M.
    """
    crossings = jax.vmap(gate_crossing, in_axes=(None, None, 0, 0, 0, None))(
        p0, p1, course.pos, course.yaw, course.size, radius_m)
    active = course.mask
    is_next = jnp.arange(course.max_gates) == next_gate
    passed_next = jnp.any(crossings.passed & is_next & active)
    crashed_frame = jnp.any(active & crossings.frame_hit)
    # The segment's height is linear, so its lowest point is an end; p0 was checked last step.
    crashed_floor = below_floor(p1[2], radius_m)
    out = jnp.any(p1 < course.bounds_lo) | jnp.any(p1 > course.bounds_hi)
    return GateEvents(passed_next=passed_next, crashed_frame=crashed_frame,
                      crashed_floor=crashed_floor, out_of_bounds=out)
