"""The random numbers of a course and of an episode start, drawn in one of two ways.

"block", what training draws: every number a course needs from one draw of its key, and every
other number of a start from one more. Each `jax.random` call (and each `split` or `fold_in`)
lowers to its own threefry hash, and XLA compiles every one of them separately: a course and a
start drawn number by number held 28 of the 45 hashes of a training iteration (measured on a
2-core CPU: 80 separate draws compile in 4.0 s, one draw of the same numbers in 0.1 s).

"harness_1_0", what the evaluation harness draws: the calls of harness 1.0, one per number,
exactly as they were, so that the benchmark's episodes (Track Alpha's starts and winds, the
held-out random courses) stay what they have been since (`eval.harness`).

Both hand the same quantities, by name, to the code that builds the course and the start.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

DRAWS = ("block", "harness_1_0")

# harness 1.0 folds these out of a course's key for the draws added after its first version
_TURN_BIAS_STREAM = 0x7B1A5
_TURN_FLIP_STREAM = 0x7B1A6
_SPACING_STREAM = 0x7B1A7
_CLIMB_STREAM = 0x7B1A8
_ALONG_STREAM = 0xA10  # ... and the along-course draws out of a start's key


def uniform_block(key: jax.Array, shapes: dict[str, tuple[int, ...]]) -> dict[str, jax.Array]:
    """Uniform numbers in [-1, 1), one array of the given shape per name, from one draw of `key`.

    The names' order fixes which numbers each gets: a block with a name appended keeps the
    numbers of the names before it.
    """
    sizes = [math.prod(shape) for shape in shapes.values()]
    flat = jax.random.uniform(key, (sum(sizes),), minval=-1.0, maxval=1.0)
    out, at = {}, 0
    for (name, shape), size in zip(shapes.items(), sizes):
        out[name] = flat[at:at + size].reshape(shape)
        at += size
    return out


def unit(u: jax.Array) -> jax.Array:
    """A number of `uniform_block` in [-1, 1) mapped to [0, 1)."""
    return 0.5 * (u + 1.0)


def uniform_int(u: jax.Array, lo, hi) -> jax.Array:
    """A number of `uniform_block` mapped to an integer uniform over lo .. hi - 1 (int32; lo
    where hi <= lo). The clamp keeps float rounding at the top of [0, 1) inside the range."""
    return jnp.maximum(jnp.minimum(lo + jnp.floor(unit(u) * (hi - lo)), hi - 1), lo).astype(jnp.int32)


def course_numbers(key: jax.Array, stage, max_gates: int, draws: str = "block") -> dict[str, jax.Array]:
    """A course's random quantities for one stage row (`StageTable.at(i)`): "turn" (max_gates,)
    uniform in +-max_turn_deg (rad); "flipped" (its mean turn reverses, with probability
    turn_flip) and "flip_at" (the gate where, uniform over 2 .. max(n - 1, 3) - 1); and uniform
    numbers in [-1, 1) that the course scales by its stage: "bias" (), "spacing", "climb", "yaw",
    "size" (max_gates,), "noise" (max_gates, 3), "start" (3,), "heading" ()."""
    m = max_gates
    max_turn = stage.max_turn_deg * jnp.pi / 180
    flip_hi = jnp.maximum(stage.n_gates - 1, 3)
    if draws == "harness_1_0":
        k_turn, k_noise, k_yaw, k_size, k_start, k_head = jax.random.split(key, 6)
        k_flip, k_flip_at = jax.random.split(jax.random.fold_in(key, _TURN_FLIP_STREAM))
        signed = lambda k, shape: jax.random.uniform(k, shape, minval=-1.0, maxval=1.0)  # noqa: E731
        return {
            "turn": jax.random.uniform(k_turn, (m,), minval=-max_turn, maxval=max_turn),
            "flipped": jax.random.uniform(k_flip, ()) < stage.turn_flip,
            "flip_at": jax.random.randint(k_flip_at, (), 2, flip_hi),
            "bias": signed(jax.random.fold_in(key, _TURN_BIAS_STREAM), ()),
            "spacing": signed(jax.random.fold_in(key, _SPACING_STREAM), (m,)),
            "climb": signed(jax.random.fold_in(key, _CLIMB_STREAM), (m,)),
            "noise": signed(k_noise, (m, 3)), "yaw": signed(k_yaw, (m,)), "size": signed(k_size, (m,)),
            "start": signed(k_start, (3,)), "heading": signed(k_head, ())}
    check_draws(draws)
    u = uniform_block(key, {"turn": (m,), "flip": (), "flip_at": (), "bias": (), "spacing": (m,),
                            "climb": (m,), "noise": (m, 3), "yaw": (m,), "size": (m,), "start": (3,),
                            "heading": ()})
    u.update(turn=u["turn"] * max_turn, flipped=unit(u.pop("flip")) < stage.turn_flip,
             flip_at=uniform_int(u["flip_at"], 2, flip_hi))
    return u


def start_numbers(key: jax.Array, along_fraction: tuple[float, float],
                  draws: str = "block") -> tuple[jax.Array, dict[str, jax.Array], jax.Array]:
    """(the course's key, a start's other random quantities, the episode's own key): "wind_angle"
    uniform in [-pi, pi); "wind" in [0, 1) (of the stage's mean-wind limit); "along" in
    `along_fraction` (of the segment to the start gate); "along_speed" in [0, 1) (of the start's
    speed limit); "dynamics" (3,), "along_pos" (3,), "along_heading" () in [-1, 1)."""
    lo, hi = along_fraction
    if draws == "harness_1_0":
        k_course, k_wind_dir, k_wind_mag, k_dyn, k_next = jax.random.split(key, 5)
        k_u, k_speed, k_pos, k_head = jax.random.split(jax.random.fold_in(key, _ALONG_STREAM), 4)
        return k_course, {
            "wind_angle": jax.random.uniform(k_wind_dir, (), minval=-jnp.pi, maxval=jnp.pi),
            "wind": jax.random.uniform(k_wind_mag, ()),
            "dynamics": jax.random.uniform(k_dyn, (3,), minval=-1.0, maxval=1.0),
            "along": jax.random.uniform(k_u, (), minval=lo, maxval=hi),
            "along_speed": jax.random.uniform(k_speed, ()),
            "along_pos": jax.random.uniform(k_pos, (3,), minval=-1.0, maxval=1.0),
            "along_heading": jax.random.uniform(k_head, (), minval=-1.0, maxval=1.0)}, k_next
    check_draws(draws)
    k_course, k_draw, k_next = jax.random.split(key, 3)
    u = uniform_block(k_draw, {"wind_angle": (), "wind": (), "dynamics": (3,), "along": (),
                               "along_speed": (), "along_pos": (3,), "along_heading": ()})
    u.update(wind_angle=u["wind_angle"] * jnp.pi, wind=unit(u["wind"]), along=lo + unit(u["along"]) * (hi - lo),
             along_speed=unit(u["along_speed"]))
    return k_course, u, k_next


def check_draws(draws: str) -> None:
    """ValueError naming the allowed ways unless `draws` is one of DRAWS."""
    if draws not in DRAWS:
        raise ValueError(f"draws={draws!r}: must be one of {DRAWS}")
