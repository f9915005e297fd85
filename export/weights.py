"""The deterministic policy as plain arrays: load a checkpoint, read its MLP layers, run them in NumPy.

The exported function is `tanh(mean(obs))`: every hidden layer is `tanh(x @ W + b)`, the last
layer is linear, and the action is its tanh (train/networks.py). The ONNX and C exporters take
the layers from here; `check_layers` refuses a checkpoint whose network is not that shape, so
an exporter never writes a program that flies differently from the JAX policy.
"""

from __future__ import annotations

import os
from typing import Any, Callable

import numpy as np

from icarus_jax.envs.env import ACTION_SIZE
from icarus_jax.envs.observation import OBS_SIZE

Layer = tuple[np.ndarray, np.ndarray]  # kernel (in, out) float32, bias (out,) float32


def load(path: str | os.PathLike) -> tuple[Callable, Any, dict]:
    """(policy_fn, params, meta) of a run, `best/`/`policy/` folder or the shipped policy.

    The one place the exporter loads a policy (raises `CheckpointError`, a ValueError)."""
    from icarus_jax.train.policy import load_policy
    return load_policy(path)


def policy_layers(params: Any) -> list[Layer]:
    """The policy MLP's dense layers in order, as float32 NumPy arrays."""
    tree = params.policy["params"] if "params" in params.policy else params.policy
    names = sorted(tree, key=lambda n: int(n.rsplit("_", 1)[-1]))
    if not names or any(not n.startswith("Dense_") for n in names):
        raise ValueError(f"policy network has layers {names}: only a Dense MLP can be exported")
    layers = [(np.asarray(tree[n]["kernel"], np.float32), np.asarray(tree[n]["bias"], np.float32))
              for n in names]
    sizes = [OBS_SIZE] + [b.shape[0] for _, b in layers]
    for (w, b), n_in, n_out in zip(layers, sizes, sizes[1:]):
        if w.shape != (n_in, n_out) or b.shape != (n_out,):
            raise ValueError(f"policy layer of shape {w.shape}/{b.shape}: expected ({n_in}, {n_out})")
    if sizes[-1] != ACTION_SIZE:
        raise ValueError(f"policy outputs {sizes[-1]} values, expected {ACTION_SIZE}")
    for w, b in layers:
        if not (np.all(np.isfinite(w)) and np.all(np.isfinite(b))):
            raise ValueError("policy parameters are not finite")
    return layers


def numpy_policy(layers: list[Layer], obs: np.ndarray) -> np.ndarray:
    """The deterministic action (..., 4) for observations (..., 73), in float32 like the exports."""
    x = np.asarray(obs, np.float32)
    for w, b in layers:
        x = np.tanh(x @ w + b)  # hidden layers are tanh; the last tanh is the action squash
    return x


def check_layers(policy_fn: Callable, params: Any, layers: list[Layer], n: int = 64,
                 tol: float = 1e-5) -> float:
    """Max |numpy_policy - policy_fn| on `n` fixed pseudo-random observations; raises if > tol."""
    import jax

    obs = np.random.default_rng(0).uniform(-1.5, 1.5, (n, OBS_SIZE)).astype(np.float32)
    ref = np.asarray(jax.vmap(policy_fn, in_axes=(None, 0))(params, obs))
    diff = float(np.max(np.abs(numpy_policy(layers, obs) - ref)))
    if not diff <= tol:
        raise ValueError(f"the policy is not a tanh MLP with a tanh squash (max difference {diff:.2e}); "
                         "this exporter cannot write it")
    return diff
