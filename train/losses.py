"""The PPO loss: clipped surrogate, value regression and entropy bonus, for one minibatch."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from icarus_jax.train.networks import Networks, Params, bounded_log_std, gaussian_entropy, squashed_log_prob


@struct.dataclass
class Batch:
    """Flattened transitions: leading axis is the sample."""

    obs: jax.Array  # (N, obs_size)
    u: jax.Array  # (N, action_size) pre-squash action
    log_prob: jax.Array  # (N,) behaviour log-prob
    advantage: jax.Array  # (N,)
    target: jax.Array  # (N,) value target


def ppo_loss(params: Params, nets: Networks, batch: Batch, *, clip_eps: float, vf_coef: float,
             ent_coef: float, normalize_advantage: bool) -> tuple[jax.Array, dict]:
    """Total loss and its parts (the entropy is the pre-squash Gaussian's; its std is bounded)."""
    mean = nets.mean(params, batch.obs)
    log_std = bounded_log_std(params)
    log_prob = squashed_log_prob(batch.u, mean, log_std)
    ratio = jnp.exp(log_prob - batch.log_prob)
    adv = batch.advantage
    if normalize_advantage:
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * adv)
    policy_loss = -jnp.mean(surrogate)
    value = nets.value_fn(params, batch.obs)
    value_loss = 0.5 * jnp.mean((batch.target - value) ** 2)
    entropy = gaussian_entropy(log_std)
    total = policy_loss + vf_coef * value_loss - ent_coef * entropy
    approx_kl = jnp.mean((ratio - 1.0) - (log_prob - batch.log_prob))
    clip_frac = jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))
    return total, {"loss/policy": policy_loss, "loss/value": value_loss, "loss/entropy": entropy,
                   "loss/total": total, "loss/approx_kl": approx_kl, "loss/clip_frac": clip_frac}
