"""Policy and value networks: MLPs, and a tanh-squashed Gaussian policy with an exact log-prob.

The policy's log-std is a state-independent parameter. Actions are `tanh(u)` with
`u ~ N(mean, std)`; rollouts store `u` so the update recomputes log-probs without `atanh`.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

# log(2 pi) rounded to float32, as a Python number: a jnp constant here would start JAX's backend
# and compile a program at import (0.6 s on a GPU host), and the float32 sums it enters are the same.
LOG_2PI = float(np.float32(math.log(2.0 * math.pi)))
# Pre-squash std bounds. A Gaussian entropy bonus keeps growing the std once the squash saturates
# (seen on a GPU run: std 0.6 -> 1500 in 500M steps), turning the policy into random bang-bang
# whose mean no longer says what it does; past std 1 more spread only saturates the action.
LOG_STD_MIN, LOG_STD_MAX = -5.0, 0.0


def bounded_log_std(params: "Params") -> jax.Array:
    return jnp.clip(params.log_std, LOG_STD_MIN, LOG_STD_MAX)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.tanh(nn.Dense(width, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


@struct.dataclass
class Params:
    policy: dict
    value: dict
    log_std: jax.Array  # (action_size,)


@struct.dataclass
class Networks:
    """The two networks' apply functions (static: no arrays)."""

    policy: MLP = struct.field(pytree_node=False)
    value: MLP = struct.field(pytree_node=False)

    def mean(self, params: Params, obs: jax.Array) -> jax.Array:
        return self.policy.apply(params.policy, obs)

    def value_fn(self, params: Params, obs: jax.Array) -> jax.Array:
        return self.value.apply(params.value, obs)[..., 0]


def make_modules(action_size: int, hidden: Sequence[int]) -> Networks:
    """The two networks alone, without parameters (nothing is computed)."""
    return Networks(policy=MLP(tuple(hidden), action_size, out_scale=0.01),
                    value=MLP(tuple(hidden), 1, out_scale=1.0))


def make_networks(obs_size: int, action_size: int, hidden: Sequence[int], key: jax.Array,
                  init_log_std: float) -> tuple[Networks, Params]:
    """Networks and freshly initialized parameters. The policy's last layer starts small, so the
    initial mean action is near zero: hover thrust and level flight."""
    nets = make_modules(action_size, hidden)
    k_pi, k_v = jax.random.split(key)
    dummy = jnp.zeros((1, obs_size))
    params = Params(policy=nets.policy.init(k_pi, dummy), value=nets.value.init(k_v, dummy),
                    log_std=jnp.full((action_size,), init_log_std, jnp.float32))
    return nets, params


def gaussian_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-density of u under a diagonal Gaussian, summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - 0.5 * LOG_2PI, axis=-1)


def tanh_log_det_jacobian(u: jax.Array) -> jax.Array:
    """log |d tanh(u) / du| summed over the last axis, in a form stable for large |u|."""
    return jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def squashed_log_prob(u: jax.Array, mean: jax.Array, log_std: jax.Array) -> jax.Array:
    """Log-probability of the action tanh(u): the Gaussian's, corrected for the squash."""
    return gaussian_log_prob(u, mean, log_std) - tanh_log_det_jacobian(u)


def gaussian_entropy(log_std: jax.Array) -> jax.Array:
    """Entropy of the pre-squash Gaussian."""
    return jnp.sum(log_std + 0.5 * (LOG_2PI + 1.0), axis=-1)


def sample_action(nets: Networks, params: Params, obs: jax.Array, key: jax.Array):
    """Stochastic action for rollouts: returns (action, u, log_prob)."""
    mean = nets.mean(params, obs)
    log_std = bounded_log_std(params)
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
    return jnp.tanh(u), u, squashed_log_prob(u, mean, log_std)


@dataclasses.dataclass(frozen=True)
class DeterministicPolicy:
    """The policy for evaluation, `policy(params, obs) -> action`: the mean action, squashed.

    A value, not a closure: policies of equal networks are equal and hash alike, so the harness's
    compiled evaluators (cached by policy) serve every checkpoint of one network shape."""

    nets: Networks

    def __call__(self, params: Params, obs: jax.Array) -> jax.Array:
        return jnp.tanh(self.nets.mean(params, obs))
