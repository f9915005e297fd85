"""Checkpoint I/O: the complete TrainState through orbax, and small policy files for shipping.

A run directory holds `config.json` (the resolved config), `checkpoints/<iteration>/` (orbax,
atomic: written under a temporary name and renamed when complete, so a kill mid-save leaves the
previous one loadable), `best/` and `policy/` (parameters as msgpack plus a JSON with the config
that made them). `load_policy` takes any of these and returns something `evaluate` can fly.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from icarus_jax.config import ConfigError, TrainConfig

CHECKPOINT_FORMAT = 1
POLICY_PARAMS = "policy.msgpack"
POLICY_META = "policy.json"


class CheckpointError(ValueError):
    """A checkpoint is missing, truncated, foreign or from an incompatible config."""


def _leaves_with_paths(tree) -> tuple[list[str], list[Any]]:
    flat, _ = jax.tree_util.tree_flatten_with_path(tree)
    return [jax.tree_util.keystr(p) for p, _ in flat], [x for _, x in flat]


def to_saveable(tree) -> tuple[dict[str, Any], dict[str, Any]]:
    """Leaves keyed by index, without the empty arrays orbax refuses, plus a manifest (paths,
    shapes, dtypes) that restoring checks against the template."""
    paths, leaves = _leaves_with_paths(tree)
    items, manifest = {}, []
    for i, (path, leaf) in enumerate(zip(paths, leaves)):
        arr = jnp.asarray(leaf)
        manifest.append({"path": path, "shape": list(arr.shape), "dtype": str(arr.dtype)})
        if arr.size:
            items[f"leaf_{i:05d}"] = arr
    return items, {"format": CHECKPOINT_FORMAT, "leaves": manifest}


def from_saveable(items: dict[str, Any], manifest: dict[str, Any], template):
    """Rebuild a pytree shaped like `template` from `to_saveable`'s output, checking the match."""
    paths, leaves = _leaves_with_paths(template)
    saved = manifest.get("leaves", [])
    if len(saved) != len(leaves):
        raise CheckpointError(f"checkpoint holds {len(saved)} arrays, this config expects {len(leaves)}")
    out = []
    for i, (path, leaf, meta) in enumerate(zip(paths, leaves, saved)):
        arr = jnp.asarray(leaf)
        if tuple(meta["shape"]) != arr.shape:
            raise CheckpointError(f"{path}: checkpoint shape {tuple(meta['shape'])} != expected {arr.shape}"
                                  " (was it made with another num_envs, network or observation size?)")
        out.append(items[f"leaf_{i:05d}"] if arr.size else arr)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), out)


class TrainCheckpointer:
    """Keeps the `keep` most recent complete TrainState checkpoints of one run."""

    def __init__(self, run_dir: str | os.PathLike, keep: int = 3):
        import orbax.checkpoint as ocp
        self._ocp = ocp
        self.directory = Path(run_dir).absolute() / "checkpoints"
        self.manager = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True),
            item_names=("state", "manifest"))

    def save(self, iteration: int, state) -> None:
        items, manifest = to_saveable(state)
        self.manager.save(int(iteration), args=self._ocp.args.Composite(
            state=self._ocp.args.StandardSave(items), manifest=self._ocp.args.JsonSave(manifest)))
        self.manager.wait_until_finished()

    def latest(self) -> int | None:
        self.manager.reload()
        return self.manager.latest_step()

    def restore(self, template, iteration: int | None = None):
        """The newest complete checkpoint (or `iteration`), shaped like `template`."""
        step = self.latest() if iteration is None else iteration
        if step is None:
            raise CheckpointError(f"no complete checkpoint in {self.directory}")
        manifest = self.manager.restore(step, args=self._ocp.args.Composite(
            manifest=self._ocp.args.JsonRestore()))["manifest"]
        items, _ = to_saveable(template)
        abstract = jax.tree_util.tree_map(self._ocp.utils.to_shape_dtype_struct, items)
        try:
            restored = self.manager.restore(step, args=self._ocp.args.Composite(
                state=self._ocp.args.StandardRestore(abstract)))["state"]
        except (ValueError, KeyError, FileNotFoundError) as err:
            raise CheckpointError(f"checkpoint {self.directory / str(step)} is unreadable: {err}") from err
        return from_saveable(restored, manifest, template), step

    def close(self) -> None:
        self.manager.close()


def _atomic_write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.chmod(tmp, 0o644)  # mkstemp makes 0600; a policy is meant to be shared
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def save_policy(directory: str | os.PathLike, params, config: TrainConfig, meta: dict | None = None) -> Path:
    """Write a small, self-contained policy: parameters (msgpack) and the config that made them."""
    from flax import serialization
    directory = Path(directory)
    _atomic_write(directory / POLICY_PARAMS, serialization.to_bytes(jax.device_get(params)))
    doc = {"format": CHECKPOINT_FORMAT, "config": config.to_json(), **(meta or {})}
    _atomic_write(directory / POLICY_META, json.dumps(doc, indent=2, default=float).encode())
    return directory


def _policy_dir(path: Path) -> Path:
    """Resolve a run directory, a `best/` or `policy/` directory, or a policy file to its folder."""
    if path.is_file():
        path = path.parent
    for candidate in (path, path / "best", path / "policy"):
        if (candidate / POLICY_META).is_file():
            return candidate
    if (path / "checkpoints").is_dir() or (path / "config.json").is_file():
        raise CheckpointError(f"{path}: run has no exported policy yet (best/ or policy/); "
                              "it is written at the first evaluation or when training ends")
    raise CheckpointError(f"{path}: not a run directory, policy directory or policy file")


def load_policy(path: str | os.PathLike) -> tuple[Callable, Any, dict]:
    """(policy_fn, params, meta) from a run, `best/`/`policy/` directory or the shipped policy.

    `policy_fn(params, obs) -> action` is deterministic (the squashed mean).
    """
    from flax import serialization
    from icarus_jax.envs.observation import OBS_SIZE
    from icarus_jax.train.networks import make_networks, make_policy_fn

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    directory = _policy_dir(path)
    try:
        meta = json.loads((directory / POLICY_META).read_text())
        config = TrainConfig.from_json(meta["config"])
    except (json.JSONDecodeError, KeyError, TypeError, ConfigError) as err:
        raise CheckpointError(f"{directory / POLICY_META}: not an icarus_jax policy ({err})") from err
    nets, template = make_networks(OBS_SIZE, 4, config.hidden, jax.random.PRNGKey(0), config.init_log_std)
    blob = (directory / POLICY_PARAMS).read_bytes() if (directory / POLICY_PARAMS).is_file() else b""
    try:
        params = serialization.from_bytes(template, blob)
    except Exception as err:  # msgpack raises several types for truncated data
        raise CheckpointError(f"{directory / POLICY_PARAMS}: truncated or foreign parameters ({err})") from err
    for a, b in zip(jax.tree_util.tree_leaves(template), jax.tree_util.tree_leaves(params)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"{directory}: parameter shapes do not match its config.json")
    meta["directory"] = str(directory)
    return make_policy_fn(nets), params, meta


PRETRAINED_DIR = Path(__file__).parent / "pretrained"


def pretrained_path() -> Path:
    """Where the shipped policy lives inside the package."""
    return PRETRAINED_DIR
