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
import numpy as np
import pytest

from icarus_jax.envs.course import (
    build_gates, course_events, frame_distance, gate_crossing, track_alpha)
from icarus_jax.envs.drone import GATE_DEPTH_M, GATE_FRAME_WIDTH_M, MAX_GATES
from icarus_jax.envs.stages import DEFAULT_STAGES, StageConfig, stack_stages

RADIUS_M = 0.12  # the drone's collision radius used below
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
    # Both endpoints lie far outside the aperture sideways; the line crosses the plane at the centre.
    assert _cross(crossing, (-0.2, -2.0, 1.0), (0.2, 2.0, -1.0), yaw) == (True, False, False)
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
    c = draw(_table(n_gates=5, layout="slalom", lateral=lateral, pos_noise_xy=nxy), KEYS)
    y = np.asarray(c.pos[:, :5, 1])
    sides = np.where(np.arange(5) % 2 == 0, 1.0, -1.0)
    assert np.abs(y - lateral * sides).max() <= nxy + 1e-5


def test_random_layout_keeps_spacing_between_gates(draw):
    spacing, nxy, nz = 5.0, 0.5, 0.3
    c = draw(_table(n_gates=10, layout="random", spacing=spacing, lateral=40.0, height=2.5,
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
