"""A config's networks, and the small policy files a run ships: the one place both are built.

`networks_for(config)` makes the policy and value networks of a TrainConfig (the env's observation
and action sizes, the config's widths); training, the periodic evaluator, `load_policy`, the eval
and export CLIs, the benches and the notebook all get their networks here. A policy folder
(`best/`, `policy/`, the shipped one) holds the parameters as msgpack and a JSON with the config
that made them and the parameters' checksum (written last: it vouches for the parameters).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import jax
import numpy as np

import icarus_jax
from icarus_jax.checkpoint import CHECKPOINT_FORMAT, CheckpointError, first_line
from icarus_jax.config import TrainConfig, split_run_config
from icarus_jax.envs.env import ACTION_SIZE
from icarus_jax.envs.observation import OBS_SIZE
from icarus_jax.runfiles import RunFileError, atomic_write, file_digest, read_json
from icarus_jax.train.networks import DeterministicPolicy, Networks, Params, make_modules, make_networks

POLICY_PARAMS = "policy.msgpack"
POLICY_META = "policy.json"
# What makes two policies' parameters mean the same thing: the network's widths and what its
# outputs command. `--init` and bench/soup.py refuse policies that differ in either.
NETWORK_FIELDS = ("hidden", "action_mode")
PRETRAINED_DIR = Path(icarus_jax.__file__).parent / "pretrained"


def networks_for(config: TrainConfig, key: jax.Array | None = None) -> tuple[Networks, Params]:
    """The config's networks and parameters initialized from `key` (PRNGKey(0) when only the
    networks or the parameters' shapes are wanted)."""
    key = jax.random.PRNGKey(0) if key is None else key
    return make_networks(OBS_SIZE, ACTION_SIZE, config.hidden, key, config.init_log_std)


def params_like(config: TrainConfig) -> Params:
    """The shapes and dtypes of the config's parameters, none computed: the template saved ones
    are read into (an eager initialization would compile about 30 small programs first)."""
    return jax.eval_shape(lambda: networks_for(config)[1])


def modules_for(config: TrainConfig) -> Networks:
    """The config's networks without parameters (what a compiled step or evaluator applies)."""
    return make_modules(ACTION_SIZE, config.hidden)


def save_policy(directory: str | os.PathLike, params: Params, config: TrainConfig,
                meta: dict | None = None) -> Path:
    """Write a small, self-contained policy: parameters (msgpack), then the JSON with the config
    that made them and the parameters' checksum (written last: it vouches for the parameters)."""
    from flax import serialization
    directory = Path(directory)
    blob = serialization.to_bytes(jax.device_get(params))
    atomic_write(directory / POLICY_PARAMS, blob)
    doc = {"format": CHECKPOINT_FORMAT, "config": config.to_json(),
           "params_sha256": file_digest(directory / POLICY_PARAMS)[1], **(meta or {})}
    atomic_write(directory / POLICY_META, json.dumps(doc, indent=2, default=float).encode())
    return directory


def _policy_folder(path: Path) -> Path | None:
    """The policy folder `path` names: itself, else its `best/`, else its `policy/`; or None."""
    for candidate in (path, path / "best", path / "policy"):
        if (candidate / POLICY_META).is_file():
            return candidate
    return None


def _policy_dir(path: Path) -> Path:
    """Resolve a run directory, a `best/` or `policy/` directory, or a policy file to its folder."""
    if path.is_file():
        path = path.parent
    folder = _policy_folder(path)
    if folder is not None:
        return folder
    if (path / "config.json").is_file():
        raise CheckpointError(f"{path}: run has no exported policy yet (best/ or policy/) and no "
                              "checkpoint; both are written as training goes on")
    raise CheckpointError(f"{path}: not a run directory, policy directory, checkpoint or policy file")


def _checkpoint_of(path: Path) -> tuple[Path, int | None] | None:
    """(run directory, iteration or None for the newest intact one) when `path` names a training
    checkpoint: a run's checkpoints/<iteration>/ or checkpoints/ folder, or a run that has
    checkpoints but no policy folder yet (killed before its first evaluation)."""
    if path.parent.name == "checkpoints" and path.name.isdigit() and path.is_dir():
        return path.parent.parent, int(path.name)
    if path.name == "checkpoints" and path.is_dir():
        return path.parent, None
    if _policy_folder(path) is None and (path / "checkpoints").is_dir() and (path / "config.json").is_file():
        return path, None
    return None


def _load_checkpoint_policy(run_dir: Path, step: int | None) -> tuple[DeterministicPolicy, Params, dict]:
    """The policy part of a training checkpoint, with the run's config.json."""
    from icarus_jax.checkpoint import TrainCheckpointer

    path = run_dir / "config.json"
    try:
        config, _ = split_run_config(read_json(path))
        config.validate()  # only the shapes matter here: the networks' widths and action mode
    except RunFileError as err:
        raise CheckpointError(str(err)) from None
    except (ValueError, TypeError) as err:  # ConfigError is a ValueError
        raise CheckpointError(f"{path}: not a valid run config ({err})") from None
    nets, template = modules_for(config), params_like(config)
    checkpointer = TrainCheckpointer(run_dir)
    try:
        step, params = checkpointer.restore_part(template, ".params", step)
    finally:
        checkpointer.close()
    meta = {"config": config.to_json(), "iteration": step, "source": "checkpoint",
            "directory": str(checkpointer.directory / str(step))}
    return DeterministicPolicy(nets), params, meta


def _read_meta(meta_path: Path) -> tuple[dict, TrainConfig]:
    try:
        meta = read_json(meta_path)
        return meta, TrainConfig.from_json(meta["config"]).validate()
    except RunFileError as err:
        raise CheckpointError(str(err)) from None
    except (KeyError, TypeError, ValueError) as err:  # ConfigError is a ValueError
        raise CheckpointError(f"{meta_path}: not an icarus_jax policy ({type(err).__name__}: {err})") from None


def load_policy(path: str | os.PathLike) -> tuple[DeterministicPolicy, Params, dict]:
    """(policy_fn, params, meta) from a run, `best/`/`policy/` directory or the shipped policy,
    or from a training checkpoint (checkpoints/<iteration>/, or the newest intact one of a run
    that has no policy folder yet).

    `policy_fn(params, obs) -> action` is deterministic (the squashed mean); policies of equal
    networks are equal, so the harness reuses one compiled evaluator for them.
    """
    from flax import serialization

    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"{path}: no such file or directory")
    checkpoint = _checkpoint_of(path)
    if checkpoint is not None:
        return _load_checkpoint_policy(*checkpoint)
    directory = _policy_dir(path)
    meta_path, params_path = directory / POLICY_META, directory / POLICY_PARAMS
    meta, config = _read_meta(meta_path)
    if not params_path.is_file():
        raise CheckpointError(f"{params_path}: missing")
    expected = meta.get("params_sha256")  # absent in policies written before checksums
    if expected is not None and file_digest(params_path)[1] != expected:
        raise CheckpointError(f"{params_path}: does not match the checksum in {POLICY_META} "
                              "(truncated, corrupted, or its save was interrupted)")
    nets, template = modules_for(config), params_like(config)
    try:
        params = serialization.from_bytes(template, params_path.read_bytes())
    except Exception as err:  # msgpack raises several types for truncated data
        raise CheckpointError(f"{params_path}: truncated or foreign parameters ({first_line(err)})") from None
    for a, b in zip(jax.tree_util.tree_leaves(template), jax.tree_util.tree_leaves(params)):
        if np.shape(a) != np.shape(b):
            raise CheckpointError(f"{params_path}: parameter shapes do not match the config in {POLICY_META}")
    meta["directory"] = str(directory)
    return DeterministicPolicy(nets), params, meta


def pretrained_path() -> Path:
    """Where the shipped policy lives inside the package."""
    return PRETRAINED_DIR


def initial_params(config: TrainConfig) -> Params | None:
    """The parameters `config.init` names ("pretrained", a run, a policy folder or file, or a
    training checkpoint), or None when it names none. A policy of another network shape or action
    mode is refused with one ConfigError line: its outputs would mean other things."""
    if not config.init:
        return None
    from icarus_jax.errors import ConfigError
    params, source = _init_source(config.init)
    for name in NETWORK_FIELDS:
        theirs, ours = source.get(name), getattr(config, name)
        theirs = tuple(theirs) if isinstance(theirs, list) else theirs
        if theirs != ours:
            raise ConfigError(f"init={config.init!r}: that policy has {name}={theirs!r}, this run "
                              f"{name}={ours!r}; pass --{name.replace('_', '-')} {_flag(theirs)} or another policy")
    return params


def init_hidden(init: str) -> tuple[int, ...] | None:
    """The network widths of the policy `init` names (as `initial_params` reads it; None if it
    records none): a run that starts from a policy and sets no `hidden` of its own gets these."""
    hidden = _init_source(init)[1].get("hidden")
    return tuple(hidden) if isinstance(hidden, (list, tuple)) else None


def _init_source(init: str) -> tuple[Params, dict]:
    """(parameters, training config as saved) of the policy `init` names; ConfigError if unreadable."""
    from icarus_jax.errors import ConfigError
    path = pretrained_path() if init == "pretrained" else Path(init)
    try:
        _, params, meta = load_policy(path)
    except CheckpointError as err:
        raise ConfigError(f"init={init!r}: {err}") from None
    return params, meta.get("config", {})


def _flag(value) -> str:
    return ",".join(str(v) for v in value) if isinstance(value, tuple) else str(value)
