"""Gate courses and gate geometry against hand-built points and the spec's numbers.

Segments are built in each gate's own frame by hand (x along travel, y left, z up) and mapped to
the world with an independently written rotation, at several gate yaws, so a wrong frame
transform or sign cannot hide behind a gate that faces +x.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from icarus_jax.envs.course import (
    Course, build_gates, course_events, frame_distance, gate_crossing, segment_frame_distance, track_alpha)
from icarus_jax.envs.drone import (
    FLOOR_CLEARANCE_M, GATE_DEPTH_M, GATE_FRAME_WIDTH_M, MAX_GATES, DroneParams, mj_model)
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig, stack_stages

RADIUS_M = DroneParams().radius_m  # the drone's collision radius used below
CONTROL_DT_S = DroneParams().control_dt_s
GATE_SIZE_M = 1.0
HALF = GATE_SIZE_M / 2
YAWS = (0.0, 0.7, math.pi / 2, -2.5)
CENTRE = np.array([3.0, -2.0, 2.0])


def world(local: tuple[float, float, float], yaw: float, centre=CENTRE) -> np.ndarray:
    """A point given in a gate's frame (x along travel, y left, z up) in world coordinates."""
    x, y, z = local
    forward = np.array([math.cos(yaw), math.sin(yaw), 0.0])
    left = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    return centre + x * forward + y * left + z * np.array([0.0, 0.0, 1.0])


@pytest.fixture(scope="module")
def crossing():
    return jax.jit(gate_crossing, static_argnums=5)


@pytest.fixture(scope="module")
def fdist():
    return jax.jit(frame_distance)


def _cross(crossing, p0_local, p1_local, yaw):
    c = crossing(jnp.asarray(world(p0_local, yaw)), jnp.asarray(world(p1_local, yaw)),
                 jnp.asarray(CENTRE), jnp.asarray(yaw), jnp.asarray(GATE_SIZE_M), RADIUS_M)
    return bool(c.passed), bool(c.frame_hit), bool(c.wrong_way)


def test_frame_constants_used_by_the_hand_values():
    # The hand-worked distances below assume an 8 cm wide, 5 cm deep frame bar.
    assert GATE_FRAME_WIDTH_M == pytest.approx(0.08)
    assert GATE_DEPTH_M == pytest.approx(0.05)


# -- one gate, one segment -------------------------------------------------------------------

@pytest.mark.parametrize("yaw", YAWS)
def test_line_through_centre_passes(crossing, yaw):
    assert _cross(crossing, (-0.3, 0.0, 0.0), (0.3, 0.0, 0.0), yaw) == (True, False, False)


@pytest.mark.parametrize("yaw", YAWS)
def test_crossing_point_is_interpolated_between_the_endpoints(crossing, yaw):
    # Both endpoints lie far outside the aperture sideways; the line crosses the plane at the centre
    # (and is 0.29 m in front of / behind the frame where it passes the bars' outer edges).
    assert _cross(crossing, (-1.0, -2.0, 1.0), (1.0, 2.0, -1.0), yaw) == (True, False, False)
    # ... and the mirror case: endpoints centred-ish, crossing point on the far side of the frame.
    assert _cross(crossing, (-0.1, 0.0, 0.0), (0.3, 4 * (HALF + 0.04), 0.0), yaw) == (False, True, False)


@pytest.mark.parametrize("yaw", YAWS)
def test_line_through_frame_crashes(crossing, yaw):
    bar_middle = HALF + GATE_FRAME_WIDTH_M / 2
    for y, z in ((bar_middle, 0.0), (-bar_middle, 0.2), (0.1, bar_middle), (0.0, -bar_middle)):
        assert _cross(crossing, (-0.3, y, z), (0.3, y, z), yaw) == (False, True, False), (y, z)
    # Inside the aperture but closer to the edge than the drone's radius: the body clips the bar.
    y = HALF - RADIUS_M / 2
    assert _cross(crossing, (-0.3, y, 0.0), (0.3, y, 0.0), yaw) == (False, True, False)
    # Just outside the bar, by less than the radius: still a hit.
    y = HALF + GATE_FRAME_WIDTH_M + RADIUS_M / 2
    assert _cross(crossing, (-0.3, 0.0, y), (0.3, 0.0, y), yaw) == (False, True, False)


@pytest.mark.parametrize("yaw", YAWS)
def test_inside_aperture_less_radius_passes(crossing, yaw):
    y = HALF - RADIUS_M - 0.02
    assert _cross(crossing, (-0.3, y, -y), (0.3, y, -y), yaw) == (True, False, False)


@pytest.mark.parametrize("yaw", YAWS)
def test_wrong_way_crossing_does_not_count(crossing, yaw):
    assert _cross(crossing, (0.3, 0.0, 0.0), (-0.3, 0.0, 0.0), yaw) == (False, False, True)


@pytest.mark.parametrize("yaw", YAWS)
def test_segment_beside_the_gate_is_neither(crossing, yaw):
    far = HALF + GATE_FRAME_WIDTH_M + RADIUS_M + 2.0
    assert _cross(crossing, (-0.3, far, 0.0), (0.3, far, 0.0), yaw) == (False, False, False)
    assert _cross(crossing, (-0.3, 0.0, -far), (0.3, 0.0, -far), yaw) == (False, False, False)
    # Approaching but not yet at the plane: nothing happens either.
    assert _cross(crossing, (-0.6, 0.0, 0.0), (-0.01, 0.0, 0.0), yaw) == (False, False, False)


# Hand values for a 1.0 m gate: aperture half 0.5, outer half 0.58, half depth 0.025.
FRAME_DISTANCES = [
    ((0.0, 0.0, 0.0), 0.5),  # centre: half the aperture to the inner edge
    ((0.0, 0.3, 0.1), 0.2),  # nearest inner edge is the left bar, 0.5 - 0.3
    ((0.0, -0.1, -0.45), 0.05),  # near the bottom bar
    ((1.0, 0.0, 0.0), math.hypot(1.0 - 0.025, 0.5)),  # in front of the centre
    ((0.0, 0.54, 0.0), 0.0),  # inside the bar
    ((0.0, 0.58 + 0.2, 0.0), 0.2),  # outside the outer edge
    ((0.0, 0.58 + 0.3, -(0.58 + 0.4)), 0.5),  # beyond a corner: 3-4-5
    ((0.125, 0.0, 0.54), 0.1),  # in front of the top bar
]


@pytest.mark.parametrize("yaw", YAWS)
def test_frame_distance_hand_values(fdist, yaw):
    for local, expected in FRAME_DISTANCES:
        d = fdist(jnp.asarray(world(local, yaw)), jnp.asarray(CENTRE), jnp.asarray(yaw),
                  jnp.asarray(GATE_SIZE_M))
        assert float(d) == pytest.approx(expected, abs=1e-5), local


# -- the swept body: no tunnelling, the real extent -------------------------------------------

SPEEDS_MPS = (5.0, 10.0, 20.0, 30.0, 40.0, 50.0)
PHASES = (0.0, 0.21, 0.5, 0.83)  # where in a control step the flight starts
OUTER = HALF + GATE_FRAME_WIDTH_M  # outer half-side of the 1.0 m gate's frame: 0.58
HALF_DEPTH = GATE_DEPTH_M / 2
# The flights' path parameter s, m; the start is no multiple of a step, so that no sample lands
# exactly in a gate's plane or on a contact threshold.
SWEEP_FROM_M, SWEEP_TO_M = -2.213, 2.2


def _one_gate_courses(yaws) -> Course:
    """A batch of courses (NumPy leaves) of one 1.0 m gate at CENTRE facing each of `yaws`, other
    slots parked, bounds far away."""
    n = len(yaws)
    pos = np.zeros((n, MAX_GATES, 3), np.float32)
    pos[:, :, 2] = -10.0
    pos[:, 0] = CENTRE
    yaw = np.zeros((n, MAX_GATES), np.float32)
    yaw[:, 0] = yaws
    return Course(pos=pos, yaw=yaw, size=np.full((n, MAX_GATES), GATE_SIZE_M, np.float32),
                  n_gates=np.ones(n, np.int32), start_pos=np.zeros((n, 3), np.float32),
                  start_yaw=np.zeros(n, np.float32), bounds_lo=np.full((n, 3), -1e3, np.float32),
                  bounds_hi=np.full((n, 3), 1e3, np.float32))


FLIGHT_BATCH = 288  # flights per compiled call, of FLIGHT_POINTS samples each: one compile
FLIGHT_POINTS = int(math.ceil((SWEEP_TO_M - SWEEP_FROM_M) / (min(SPEEDS_MPS) * CONTROL_DT_S))) + 2


@pytest.fixture(scope="module")
def sweep():
    """courses (F,), points (F, S + 1, 3) -> per-segment passed, frame hit, floor (F, S), numpy.

    Runs batches of FLIGHT_BATCH flights (the last one padded): one compile for all tests."""
    def flight(course, points):
        ev = jax.vmap(lambda p0, p1: course_events(course, jnp.int32(0), p0, p1, RADIUS_M))(
            points[:-1], points[1:])
        return ev.passed_next, ev.crashed_frame, ev.crashed_floor

    compiled = jax.jit(jax.vmap(flight))

    def run(courses, points):
        n = points.shape[0]
        pad = -n % FLIGHT_BATCH
        grow = lambda x: np.concatenate([x, np.repeat(x[:1], pad, 0)])  # noqa: E731  (host side)
        courses, points = jax.tree_util.tree_map(grow, courses), grow(points)
        outs = [compiled(jax.tree_util.tree_map(lambda x: x[i:i + FLIGHT_BATCH], courses),
                         points[i:i + FLIGHT_BATCH]) for i in range(0, n + pad, FLIGHT_BATCH)]
        return tuple(np.concatenate([np.asarray(o[k]) for o in outs])[:n] for k in range(3))

    return run


def _joined(*flight_sets):
    """Several `_flights` results as one batch."""
    cases = [c for fs in flight_sets for c in fs[0]]
    courses = jax.tree_util.tree_map(lambda *xs: np.concatenate(xs), *[fs[1] for fs in flight_sets])
    return cases, courses, np.concatenate([fs[2] for fs in flight_sets])


SWEEP_YAWS = (0.7, -2.5)  # gate headings of the flights below (frames off the world axes)


def _flights(directions, offsets, speeds=SPEEDS_MPS, phases=PHASES, yaws=SWEEP_YAWS):
    """Straight flights at constant speed sampled once per control step: point j at path
    parameter s_j = SWEEP_FROM_M + (j + phase) * v * dt (held at SWEEP_TO_M once past it), at
    `offset + s * direction` in the gate's frame. Returns the cases, courses and world points."""
    n_steps = FLIGHT_POINTS - 1
    assert n_steps * min(speeds) * CONTROL_DT_S > SWEEP_TO_M - SWEEP_FROM_M
    cases, local, yaw_of = [], [], []
    for name, direction in directions.items():
        for offset in offsets:
            for v in speeds:
                for phase in phases:
                    s = np.minimum(SWEEP_FROM_M + (np.arange(n_steps + 1) + phase) * v * CONTROL_DT_S,
                                   SWEEP_TO_M)
                    for yaw in yaws:
                        cases.append(dict(direction=name, offset=offset, speed=v, phase=phase, s=s))
                        local.append(np.asarray(offset)[None] + s[:, None] * np.asarray(direction)[None])
                        yaw_of.append(yaw)
    local, yaw_of = np.asarray(local), np.asarray(yaw_of)[:, None]
    forward = np.stack([np.cos(yaw_of), np.sin(yaw_of), np.zeros_like(yaw_of)], -1)
    left = np.stack([-np.sin(yaw_of), np.cos(yaw_of), np.zeros_like(yaw_of)], -1)
    points = CENTRE + local[..., :1] * forward + local[..., 1:2] * left + local[..., 2:] * [0.0, 0.0, 1.0]
    return cases, _one_gate_courses(yaw_of[:, 0]), points.astype(np.float32)


IN_PLANE = {"along y": (0.0, 1.0, 0.0), "along z": (0.0, 0.0, 1.0),
            "diagonal": (0.0, math.sqrt(0.5), math.sqrt(0.5))}


def test_flight_along_the_gate_plane_hits_the_first_bar_on_the_right_step(sweep):
    # Through the middle of the gate, in its plane (x = 0) or 10 cm in front of it: the first bar
    # on the way (the right bar along y, the bottom one along z, the bottom-right corner on the
    # diagonal) is touched when the sphere's centre comes within the radius of its outer face.
    # In front of the bar by dx beyond its half depth, that is sqrt(r^2 - dx^2) of the face's
    # plane; along the diagonal the face distance is sqrt(2) times the in-plane distance.
    cases, courses, points = _flights(IN_PLANE, [(0.0, 0.0, 0.0), (0.1, 0.0, 0.0)])
    _, frame, _ = sweep(courses, points)
    endpoint_misses = 0
    for case, hits in zip(cases, frame):
        dx = max(case["offset"][0] - HALF_DEPTH, 0.0)
        reach = math.sqrt(RADIUS_M**2 - dx**2)
        s_touch = -(OUTER * math.sqrt(2) + reach) if case["direction"] == "diagonal" else -(OUTER + reach)
        s = case["s"]
        expected = int(np.argmax(s[1:] >= s_touch))  # the segment that reaches s_touch
        assert hits.any(), case
        assert int(np.argmax(hits)) == expected, case
        # The fault this replaces: no sampled position within the radius of any bar, at any speed
        # where a step (v dt) is longer than a bar plus the sphere's diameter.
        if case["direction"] == "along y" and case["offset"][0] == 0.0:
            bars = np.abs(np.abs(s) - (HALF + GATE_FRAME_WIDTH_M / 2))  # from each bar's mid-line
            endpoint_misses += bool(np.all(bars > GATE_FRAME_WIDTH_M / 2 + RADIUS_M))
    assert endpoint_misses >= 4  # fast flights whose every sample misses the bars


def test_flight_one_centimetre_clear_of_the_frame_does_not_crash(sweep):
    clear = RADIUS_M + 0.01
    # In front of and behind the frame, clear of its faces by the radius + 1 cm, along the plane;
    # beside the side bars' and above the top bar's outer edges, in the plane itself.
    _, courses, points = _joined(
        _flights(IN_PLANE, [(HALF_DEPTH + clear, 0.0, 0.0), (-HALF_DEPTH - clear, 0.0, 0.0)]),
        _flights({"along z": IN_PLANE["along z"]}, [(0.0, OUTER + clear, 0.0), (0.0, -OUTER - clear, 0.0)]),
        _flights({"along y": IN_PLANE["along y"]}, [(0.0, 0.0, OUTER + clear)]))
    _, frame, _ = sweep(courses, points)
    assert not frame.any()


def test_flight_through_the_aperture_passes_once_at_any_speed(sweep):
    normal = {"along x": (1.0, 0.0, 0.0)}
    edge = HALF - RADIUS_M
    clear = _flights(normal, [(0.0, 0.0, 0.0), (0.0, edge - 0.01, 0.0), (0.0, 0.0, -(edge - 0.01))])
    # 1 cm closer to the edge than the radius: the body clips the bar, whatever the speed.
    clipping = _flights(normal, [(0.0, edge + 0.01, 0.0), (0.0, 0.0, edge + 0.01)])
    cases, courses, points = _joined(clear, clipping)
    passed, frame, floor = sweep(courses, points)
    n_clear = len(clear[0])
    assert not frame[:n_clear].any() and not floor.any()
    for case, p in zip(cases[:n_clear], passed[:n_clear]):
        assert p.sum() == 1 and int(np.argmax(p)) == int(np.argmax(case["s"][1:] >= 0.0)), case
    assert frame[n_clear:].any(axis=1).all()


@pytest.mark.parametrize("yaw", YAWS[:2])
def test_segment_frame_distance_of_a_crossing_segment_is_zero(yaw):
    # A 1 m step (50 m/s) whose ends are 0.46 m either side of the right bar's outer / inner edge.
    dist = jax.jit(segment_frame_distance)
    y = HALF + GATE_FRAME_WIDTH_M / 2
    args = (jnp.asarray(CENTRE), jnp.asarray(yaw), jnp.asarray(GATE_SIZE_M))
    for x, expected in ((0.0, 0.0), (0.3, 0.3 - HALF_DEPTH)):  # in the plane; 0.3 m in front
        p0, p1 = (jnp.asarray(world((x, -y + dy, 0.0), yaw)) for dy in (-0.5, 0.5))
        assert float(dist(p0, p1, *args)) == pytest.approx(expected, abs=1e-5)
        # Only the sweep sees the bar: both ends are far from it.
        for p in (p0, p1):
            assert float(dist(p, p, *args)) == pytest.approx(math.hypot(0.46, max(x - HALF_DEPTH, 0)), abs=1e-5)


def test_floor_is_touched_at_the_body_radius(sweep):
    course = _one_gate_courses([0.0, 0.0])
    just = [FLOOR_CLEARANCE_M + RADIUS_M - 0.005, FLOOR_CLEARANCE_M + RADIUS_M + 0.005]
    # From 1 m down to z in one step, then held there (a flight of the shared compiled length).
    points = np.array([[[20.0, 0.0, 1.0]] + [[20.0, 0.3, z]] * (FLIGHT_POINTS - 1) for z in just])
    _, frame, floor = sweep(course, points.astype(np.float32))
    np.testing.assert_array_equal(floor[:, 0], [True, False])  # 5 mm into / short of the clearance
    assert not frame.any()


def test_collision_radius_is_the_rotor_tips_reach():
    # Every geom of the drone in the render model (body box, arms, propeller discs), at rest:
    # the farthest reach in the rotor plane is the radius; out of it, the discs' 1.9 cm height
    # adds under 2 mm.
    params = DroneParams()
    model = mj_model(params, render=True)
    body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "drone")
    points = []
    angles = np.linspace(0.0, 2 * np.pi, 721)
    for g in np.flatnonzero(model.geom_bodyid == body):
        rot = np.zeros(9)
        mujoco.mju_quat2Mat(rot, model.geom_quat[g])
        rot = rot.reshape(3, 3)
        size, kind = model.geom_size[g], model.geom_type[g]
        if kind == mujoco.mjtGeom.mjGEOM_BOX:
            local = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)]) * size
        elif kind == mujoco.mjtGeom.mjGEOM_CYLINDER:
            rim = np.stack([size[0] * np.cos(angles), size[0] * np.sin(angles), np.zeros_like(angles)], -1)
            local = np.concatenate([rim + [0, 0, size[1]], rim - [0, 0, size[1]]])
        elif kind == mujoco.mjtGeom.mjGEOM_CAPSULE:  # a segment along local z, radius size[0]
            cap = np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], -1) * size[0]
            local = np.concatenate([cap + [0, 0, size[1] + s * size[0]] for s in (-1, 0, 1)]
                                   + [cap - [0, 0, size[1] + s * size[0]] for s in (-1, 0, 1)])
        else:
            raise AssertionError(f"geom {g} of type {kind}: extent not worked out here")
        points.append(model.geom_pos[g] + local @ rot.T)
    points = np.concatenate(points)
    planar = np.max(np.hypot(points[:, 0], points[:, 1]))
    assert planar == pytest.approx(params.radius_m, abs=1e-4)
    assert planar == pytest.approx(params.arm_length_m + 0.06, abs=1e-4)  # arm + propeller
    assert params.radius_m <= np.max(np.linalg.norm(points, axis=1)) <= params.radius_m + 0.002


# -- Track Alpha -----------------------------------------------------------------------------

def test_track_alpha_is_the_seed_track():
    course = track_alpha()
    assert int(course.n_gates) == 10
    assert bool(jnp.all(course.mask))
    pos = np.asarray(course.pos)
    np.testing.assert_allclose(np.hypot(pos[:, 0], pos[:, 1]), 8.0, atol=1e-5)
    np.testing.assert_allclose(pos[:, 2], 2.5, atol=1e-6)
    np.testing.assert_allclose(np.asarray(course.size), 1.2, atol=1e-6)
    # Evenly spaced 36 degrees apart, counter-clockwise, each facing along the circle.
    angles = np.arctan2(pos[:, 1], pos[:, 0])
    np.testing.assert_allclose(np.mod(np.diff(angles), 2 * np.pi), 2 * np.pi / 10, atol=1e-5)
    tangent = angles + np.pi / 2
    yaw_err = np.angle(np.exp(1j * (np.asarray(course.yaw) - tangent)))
    np.testing.assert_allclose(yaw_err, 0.0, atol=1e-5)


def _fly_points(course, points):
    """Feed a polyline through `course_events` step by step, advancing the next gate on passage."""
    points = jnp.asarray(points, jnp.float32)

    def body(next_gate, seg):
        p0, p1 = seg
        ev = course_events(course, next_gate, p0, p1, RADIUS_M)
        return next_gate + ev.passed_next.astype(jnp.int32), (
            ev.passed_next, ev.crashed_frame, ev.crashed_floor, ev.out_of_bounds)

    final, flags = jax.jit(lambda pts: jax.lax.scan(body, jnp.int32(0), (pts[:-1], pts[1:])))(points)
    return int(final), [np.asarray(f) for f in flags]


def _circle_points(start_deg: float, stop_deg: float, step_deg: float = 1.0) -> np.ndarray:
    a = np.deg2rad(np.arange(start_deg, stop_deg + 1e-9, step_deg))
    return np.stack([8.0 * np.cos(a), 8.0 * np.sin(a), np.full_like(a, 2.5)], -1)


def test_points_along_the_circle_pass_all_track_alpha_gates_in_order():
    # From near the start (half a gap before gate 0) once round counter-clockwise, 1 degree a
    # step, on half degrees so that no point lies exactly in a gate's plane.
    points = _circle_points(-17.5, 340.5)
    n_passed, (passed, frame, floor, out) = _fly_points(track_alpha(), points)
    assert n_passed == 10
    assert not frame.any() and not floor.any() and not out.any()
    # Gate k sits at 36 k degrees; segment j spans angles -17.5 + j to -16.5 + j, so gate k is
    # crossed by segment j = 17 + 36 k.
    np.testing.assert_array_equal(np.flatnonzero(passed), 17 + 36 * np.arange(10))


def test_flying_the_circle_backwards_passes_nothing():
    points = _circle_points(-17.5, 340.5)[::-1]
    n_passed, (_, frame, _, _) = _fly_points(track_alpha(), points)
    assert n_passed == 0
    assert not frame.any()


def test_gates_count_only_in_order():
    # From 20 degrees to 80: through gates 1 and 2 (36, 72 deg) while gate 0 is next.
    n_passed, (passed, frame, _, _) = _fly_points(track_alpha(), _circle_points(20.5, 80.5))
    assert n_passed == 0 and not passed.any() and not frame.any()


def test_floor_and_bounds_end_a_flight():
    course = track_alpha()
    down = np.array([[8.0, -2.0, 1.0], [8.0, -2.0, 0.01]])
    _, (_, _, floor, out) = _fly_points(course, down)
    assert floor[0] and not out[0]
    away = np.array([[8.0, -2.0, 2.5], [40.0, -2.0, 2.5]])
    _, (_, _, floor, out) = _fly_points(course, away)
    assert out[0] and not floor[0]


def test_side_hit_without_crossing_crashes():
    # Flying along the gate plane's normal direction into the left bar's side, stopping 5 cm
    # from its outer face, never crosses the plane through the frame: the radius check catches it.
    course = track_alpha()
    g, yaw = np.asarray(course.pos[0]), float(course.yaw[0])
    outer = 0.6 + GATE_FRAME_WIDTH_M
    p0 = world((0.0, outer + 1.0, 0.0), yaw, centre=g)
    p1 = world((0.0, outer + 0.05, 0.0), yaw, centre=g)
    n_passed, (_, frame, _, _) = _fly_points(course, np.stack([p0, p1]))
    assert n_passed == 0 and frame[0]


# -- build_gates -----------------------------------------------------------------------------

def _table(**fields):
    return stack_stages((StageConfig(**fields),))


@pytest.fixture(scope="module")
def draw():
    """jit(vmap(build_gates)) over keys for a one-stage table."""
    return jax.jit(jax.vmap(lambda table, key: build_gates(table.at(0), key), in_axes=(None, 0)))


KEYS = jax.random.split(jax.random.PRNGKey(3), 64)


def test_gate_centres_are_clamped_above_half_a_metre(draw):
    c = draw(_table(n_gates=10, height=0.5, pos_noise_z=0.4), KEYS)
    z = np.asarray(c.pos[:, :, 2])
    assert z.min() >= 0.5 - 1e-6
    assert np.mean(np.isclose(z, 0.5)) > 0.3  # about half the draws fall below and are clamped
    assert np.asarray(c.start_pos[:, 2]).min() >= 0.5 - 1e-6


def test_courses_are_padded_to_max_gates_with_count_and_mask(draw):
    c = draw(_table(n_gates=3), KEYS)
    assert c.pos.shape == (64, MAX_GATES, 3) and c.yaw.shape == (64, MAX_GATES)
    assert c.size.shape == (64, MAX_GATES)
    np.testing.assert_array_equal(np.asarray(c.n_gates), 3)
    mask = np.asarray(jax.vmap(lambda course: course.mask)(c))
    assert mask[:, :3].all() and not mask[:, 3:].any()
    # Unused slots are parked out of the flight volume, below the floor.
    assert np.all(np.asarray(c.pos[:, 3:, 2]) < 0.0)


def test_straight_layout_positions_within_noise(draw):
    spacing, height, nxy, nz, yaw_deg = 4.0, 2.2, 0.3, 0.1, 10.0
    c = draw(_table(n_gates=6, layout="straight", spacing=spacing, height=height,
                    pos_noise_xy=nxy, pos_noise_z=nz, yaw_noise_deg=yaw_deg), KEYS)
    pos = np.asarray(c.pos[:, :6])
    i = np.arange(6)
    err_x = pos[:, :, 0] - spacing * (i + 1)
    assert np.abs(err_x).max() <= nxy + 1e-5
    assert np.abs(pos[:, :, 1]).max() <= nxy + 1e-5
    assert np.abs(pos[:, :, 2] - height).max() <= nz + 1e-5
    assert np.abs(np.asarray(c.yaw[:, :6])).max() <= np.deg2rad(yaw_deg) + 1e-5
    # The noise is really there (IID, uniform): it spreads over most of its range.
    assert np.abs(err_x).max() > 0.8 * nxy and err_x.std() > 0.4 * nxy / math.sqrt(3)
    # The drone starts before gate 1 heading for it.
    start = np.asarray(c.start_pos)
    assert np.all(start[:, 0] < pos[:, 0, 0] - 2.0)


def test_slalom_alternates_sides(draw):
    lateral, nxy = 1.5, 0.5
    c = draw(_table(n_gates=5, layout="slalom", lateral_m=lateral, pos_noise_xy=nxy), KEYS)
    y = np.asarray(c.pos[:, :5, 1])
    sides = np.where(np.arange(5) % 2 == 0, 1.0, -1.0)
    assert np.abs(y - lateral * sides).max() <= nxy + 1e-5


def test_random_layout_keeps_spacing_between_gates(draw):
    spacing, nxy, nz = 5.0, 0.5, 0.3
    c = draw(_table(n_gates=10, layout="random", spacing=spacing, max_turn_deg=40.0, height=2.5,
                    pos_noise_xy=nxy, pos_noise_z=nz), KEYS)
    gaps = np.linalg.norm(np.diff(np.asarray(c.pos), axis=1), axis=-1)
    worst = 2 * math.sqrt(2 * nxy**2 + nz**2)  # both gates' noise pulling apart
    assert np.all(np.abs(gaps - spacing) <= worst + 1e-4)
    # Different keys give different shapes of course, not just jitter.
    assert np.ptp(np.asarray(c.pos[:, -1, 1])) > 5.0


def test_different_keys_give_different_courses(draw):
    for stage in DEFAULT_STAGES:
        c = draw(stack_stages((stage,)), KEYS)
        pos = np.asarray(c.pos[:, : stage.n_gates]).reshape(len(KEYS), -1)
        assert len({tuple(np.round(p, 6)) for p in pos}) == len(KEYS)
        assert len({tuple(np.round(s, 6)) for s in np.asarray(c.start_pos)}) == len(KEYS)
    # ... and the same key the same course.
    a, b = draw(_table(), KEYS), draw(_table(), KEYS)
    np.testing.assert_array_equal(np.asarray(a.pos), np.asarray(b.pos))


def test_build_gates_vmapped_matches_single_calls_and_stage_is_data(draw):
    table = stack_stages(DEFAULT_STAGES)
    traces = []

    @jax.jit
    def one(stage, key):
        traces.append(1)
        return build_gates(table.at(stage), key)

    for stage, n in enumerate((3, 5, 10)):
        c = one(jnp.int32(stage), KEYS[0])
        assert int(c.n_gates) == n
    assert len(traces) == 1  # a stage is data: no retrace for another stage
    # The vmapped draw over keys gives each key's single draw (stage 1 alone = stage 1 of three).
    batched = draw(stack_stages(DEFAULT_STAGES[1:2]), KEYS)
    single = one(jnp.int32(1), KEYS[5])
    for f in ("pos", "yaw", "size", "start_pos", "start_yaw"):
        np.testing.assert_allclose(np.asarray(getattr(batched, f)[5]), np.asarray(getattr(single, f)),
                                   atol=1e-5, err_msg=f)


def test_circle_layout_with_track_alpha_numbers_is_track_alpha(draw):
    n, radius = 10, 8.0
    stage = StageConfig(
        n_gates=n, layout="circle", spacing=2 * radius * math.sin(math.pi / n), height=2.5,
        gate_size=1.2, pos_noise_xy=0.0, pos_noise_z=0.0, yaw_noise_deg=0.0, size_noise=0.0,
        heading_noise_deg=0.0, start_noise_m=0.0)
    built = draw(stack_stages((stage,)), KEYS)
    alpha = track_alpha()
    for f in dataclasses.fields(alpha):
        got, want = np.asarray(getattr(built, f.name)[1]), np.asarray(getattr(alpha, f.name))
        if f.name == "yaw" or f.name == "start_yaw":
            got, want = np.angle(np.exp(1j * got)), np.angle(np.exp(1j * want))
        np.testing.assert_allclose(got, want, atol=1e-4, err_msg=f.name)


def test_turn_bias_gives_sustained_turns_both_ways_and_nothing_without_it(draw):
    # No jitter, a bias of up to 36 deg (Track Alpha's turn per gate): each course turns by one
    # constant angle at every gate (the first half of it before gate 1), within the bias.
    bias = 36.0
    c = draw(_table(n_gates=10, layout="random", max_turn_deg=0.0, turn_bias_deg=bias, yaw_noise_deg=0.0,
                    pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    yaw = np.unwrap(np.asarray(c.yaw[:, :10]), axis=1)
    turns = np.diff(yaw, axis=1)  # (keys, 9)
    np.testing.assert_allclose(turns, turns[:, :1] * np.ones((1, 9)), atol=1e-4)
    np.testing.assert_allclose(yaw[:, 0], turns[:, 0] / 2, atol=1e-4)
    assert np.abs(turns).max() <= np.radians(bias) + 1e-5
    assert (turns[:, 0] > np.radians(18)).any() and (turns[:, 0] < -np.radians(18)).any()  # both ways
    # Consecutive gates keep the spacing: a constant turn puts them on a circle of radius
    # spacing / (2 sin(turn / 2)) (Track Alpha: 4.94 m apart at 36 deg, radius 8 m).
    gaps = np.linalg.norm(np.diff(np.asarray(c.pos[:, :10]), axis=1), axis=-1)
    np.testing.assert_allclose(gaps, 5.0, atol=1e-4)
    # Without a bias the walk turns by independent draws in +-max_turn_deg about no mean turn:
    # every turn inside that band, both ways, and the courses' mean turns centred on zero (the
    # mean of 9 uniform turns in +-40 deg has a standard deviation of 40 / sqrt(27) = 7.7 deg).
    plain = draw(_table(n_gates=10, layout="random", max_turn_deg=40.0, yaw_noise_deg=0.0, pos_noise_xy=0.0,
                        pos_noise_z=0.0), KEYS)
    t = np.diff(np.unwrap(np.asarray(plain.yaw[:, :10]), axis=1), axis=1)
    assert np.abs(t).max() <= np.radians(40) + 1e-5
    assert (t > np.radians(30)).any() and (t < -np.radians(30)).any()
    mean_turn = t.mean(axis=1)
    assert abs(mean_turn.mean()) < 3 * np.radians(40 / np.sqrt(27)) / np.sqrt(len(KEYS))


def _self_crossings(xy: np.ndarray) -> int:
    """How many pairs of non-adjacent segments of the polyline xy (points, 2) properly cross."""
    def side(a, b, c):
        return np.sign((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]))
    n = len(xy) - 1
    return sum(side(xy[j], xy[j + 1], xy[k]) * side(xy[j], xy[j + 1], xy[k + 1]) < 0
               and side(xy[k], xy[k + 1], xy[j]) * side(xy[k], xy[k + 1], xy[j + 1]) < 0
               for j in range(n) for k in range(j + 2, n))


def _paths(c) -> np.ndarray:
    """Each course's flight line in xy: the start, then its 10 gates."""
    return np.concatenate([np.asarray(c.start_pos)[:, None, :2], np.asarray(c.pos[:, :10, :2])], axis=1)


def test_turn_flip_reverses_the_mean_turn_once_on_its_share_of_courses(draw):
    # No jitter: each course turns by one constant angle, and on about half of them (turn_flip
    # 0.5) by minus that angle from one gate on, a gate between the third and the ninth.
    c = draw(_table(n_gates=10, layout="random", max_turn_deg=0.0, turn_bias_deg=60.0, turn_flip=0.5,
                    yaw_noise_deg=0.0, pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    turns = np.diff(np.unwrap(np.asarray(c.yaw[:, :10]), axis=1), axis=1)  # (keys, 9): turn at gates 2..10
    first = turns[:, :1]
    flipped = ~np.all(np.isclose(turns, first, atol=1e-4), axis=1)
    for row, t0 in zip(turns[flipped], first[flipped, 0]):
        k = np.argmax(~np.isclose(row, t0, atol=1e-4))  # the first reversed turn
        np.testing.assert_allclose(row[:k], t0, atol=1e-4)
        np.testing.assert_allclose(row[k:], -t0, atol=1e-4)  # both ways in one course
        assert 1 <= k <= 7
    assert 0.25 < flipped.mean() < 0.75
    # without a flip chance no course reverses
    plain = draw(_table(n_gates=10, layout="random", max_turn_deg=0.0, turn_bias_deg=60.0,
                        yaw_noise_deg=0.0, pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    plain_turns = np.diff(np.unwrap(np.asarray(plain.yaw[:, :10]), axis=1), axis=1)
    np.testing.assert_allclose(plain_turns, plain_turns[:, :1] * np.ones((1, 9)), atol=1e-4)


def test_sharp_reversing_turns_cross_the_path_and_gentle_arcs_never_do(draw):
    quiet = dict(n_gates=10, layout="random", max_turn_deg=0.0, yaw_noise_deg=0.0, pos_noise_xy=0.0,
                 pos_noise_z=0.0, start_noise_m=0.0)
    # A constant turn of at most 30 deg a gate sweeps at most 285 deg over the course: an arc of a
    # circle shorter than a full turn, which cannot cross itself.
    arcs = draw(_table(turn_bias_deg=30.0, **quiet), KEYS)
    assert all(_self_crossings(p) == 0 for p in _paths(arcs))
    # Turns of up to 60 deg that reverse part-way: a loop one way, then the other (a figure-8).
    eights = draw(_table(turn_bias_deg=60.0, turn_flip=1.0, **quiet), KEYS)
    crossings = [_self_crossings(p) for p in _paths(eights)]
    assert sum(n > 0 for n in crossings) >= 4


def test_climb_walks_the_gates_altitude_within_its_band(draw):
    height, climb = 2.5, 1.0
    c = draw(_table(n_gates=10, layout="random", max_turn_deg=40.0, height=height, climb_m=climb,
                    pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    z = np.asarray(c.pos[:, :10, 2])
    assert z.min() >= 1.0 - 1e-5 and z.max() <= 2 * height - 1.0 + 1e-5
    assert np.all(np.abs(np.diff(z, axis=1)) <= climb + 1e-5)
    assert np.all(np.abs(z[:, 0] - height) <= climb + 1e-5)  # the start is at the nominal height
    assert (np.ptp(z, axis=1) >= 2.0).any()  # a 2 m climb or drop within a course (split-S's)
    assert (z[:, 1:] > z[:, :-1] + 0.5).any() and (z[:, 1:] < z[:, :-1] - 0.5).any()  # up and down
    flat = draw(_table(n_gates=10, layout="random", max_turn_deg=40.0, height=height,
                       pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    assert np.all(np.asarray(flat.pos[:, :10, 2]) == np.float32(height))


def test_spacing_noise_varies_the_gaps_within_its_range(draw):
    spacing, noise = 5.0, 0.3
    c = draw(_table(n_gates=10, layout="random", max_turn_deg=40.0, spacing=spacing, spacing_noise=noise,
                    pos_noise_xy=0.0, pos_noise_z=0.0), KEYS)
    gaps = np.linalg.norm(np.diff(np.asarray(c.pos[:, :10]), axis=1), axis=-1)
    assert gaps.min() >= spacing * (1 - noise) - 1e-4 and gaps.max() <= spacing * (1 + noise) + 1e-4
    assert np.ptp(gaps) > spacing * noise  # spread over the range, not one length
    # the first gate is one step from the start, along the start's heading
    first = np.linalg.norm(np.asarray(c.pos[:, 0, :2]) - np.asarray(c.start_pos[:, :2]), axis=-1)
    assert first.min() >= spacing * (1 - noise) - 0.2 - 1e-4  # within the start's own +-0.1 m noise


def test_generalist_stages_end_in_a_stage_with_every_track_feature():
    from icarus_jax.envs.stages import GENERALIST_STAGES, SEED_STAGES, STAGE_SETS

    assert STAGE_SETS["generalist"] is GENERALIST_STAGES and GENERALIST_STAGES[:3] == SEED_STAGES
    last = GENERALIST_STAGES[-1]
    assert last.layout == "random" and last.n_gates == 10
    assert last.turn_bias_deg > 36 and last.turn_flip > 0 and last.climb_m > 0 and last.spacing_noise > 0
    assert last.gate_size - last.size_noise <= 0.8 + 1e-9  # slalom_tight's 0.8 m apertures are in range
    stack_stages(GENERALIST_STAGES)  # valid
    with pytest.raises(ValueError, match=r"^stage\.turn_flip=1\.5: must be in \[0, 1\]$"):
        StageConfig(turn_flip=1.5).validate()
    with pytest.raises(ValueError, match=r"^stage\.climb_m=-1\.0: must be in \[0, 5\] m$"):
        StageConfig(climb_m=-1.0).validate()
