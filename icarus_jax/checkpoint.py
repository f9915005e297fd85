"""Checkpoint I/O: the complete TrainState through orbax.

A run directory holds `config.json` (the resolved config), `checkpoints/<iteration>/` (orbax,
atomic: written under a temporary name and renamed when complete, then sealed by a checksum file
written last; restore verifies it and falls back to the newest intact checkpoint), and the policy
folders `best/` and `policy/` (written and read by `icarus_jax.train.policy`, which knows the
networks; this module knows no network, env or trainer).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any, Callable

import jax
import numpy as np

from icarus_jax.runfiles import DiskError, disk_error, verify_checksums, write_checksums

CHECKPOINT_FORMAT = 1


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
    # One transfer for the host's leaves (a sweep's seeds are saved from a host copy):
    # jnp.asarray of a NumPy array compiles a program per shape, 53 of them for a TrainState.
    for i, (path, arr) in enumerate(zip(paths, jax.device_put(leaves))):
        manifest.append({"path": path, "shape": list(arr.shape), "dtype": str(arr.dtype)})
        if arr.size:
            items[f"leaf_{i:05d}"] = arr
    return items, {"format": CHECKPOINT_FORMAT, "leaves": manifest}


def from_saveable(items: dict[str, Any], manifest: dict[str, Any], template):
    """Rebuild a pytree shaped like `template` from `to_saveable`'s output, checking the match."""
    check_manifest(manifest, template)
    _, leaves = _leaves_with_paths(template)
    # Through the host, then one uncommitted transfer: restored arrays committed to a device,
    # unlike the ones training makes, would have the first chunk after a resume lowered twice;
    # jnp.asarray would compile a program per leaf shape.
    out = jax.device_put([np.asarray(items[f"leaf_{i:05d}"]) if np.size(leaf) else np.asarray(leaf)
                          for i, leaf in enumerate(leaves)])
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(template), out)


class NoCheckpoint(CheckpointError):
    """The run has no checkpoint folder at all (killed before its first save)."""


class CheckpointIncompatible(CheckpointError):
    """The checkpoint is intact but was made by a config with other shapes."""


def check_manifest(manifest: dict[str, Any], template) -> None:
    """Raise CheckpointIncompatible unless the manifest's arrays have the template's shapes."""
    paths, leaves = _leaves_with_paths(template)
    saved = manifest.get("leaves", []) if isinstance(manifest, dict) else []
    if len(saved) != len(leaves):
        raise CheckpointIncompatible(f"checkpoint holds {len(saved)} arrays, this config expects {len(leaves)}")
    for path, leaf, meta in zip(paths, leaves, saved):
        if tuple(meta["shape"]) != np.shape(leaf):
            raise CheckpointIncompatible(
                f"{path}: checkpoint shape {tuple(meta['shape'])} != expected {np.shape(leaf)}"
                " (was it made with another num_envs, network or observation size?)")


_ORBAX_TMP = ".orbax-checkpoint-tmp"
_DELETING = ".deleting-"
CORRUPT_DIR = "corrupt_checkpoints"


def first_line(err: BaseException) -> str:
    text = str(err).strip().splitlines()
    return f"{type(err).__name__}: {text[0][:200]}" if text else type(err).__name__


class TrainCheckpointer:
    """The `keep` most recent intact TrainState checkpoints of one run, in checkpoints/<iteration>/.

    orbax writes a checkpoint under a temporary name and renames it when complete; then the
    checksums of all its files are written last (runfiles.CHECKSUMS). A checkpoint without them,
    or whose files do not match them, is not intact: restore reports it and takes an older one.
    Old checkpoints are deleted only once a newer one is intact.
    """

    def __init__(self, run_dir: str | os.PathLike, keep: int = 3, log: Callable[[str], None] = print):
        self.run_dir = Path(run_dir).absolute()
        self.directory = self.run_dir / "checkpoints"
        self.keep = keep
        self._log = log
        self._orbax = None
        self._intact: dict[int, str | None] = {}  # step -> problem (None: intact), verified once
        self._prepared = False

    def _checkpointer(self):
        if self._orbax is None:
            import orbax.checkpoint as ocp
            self._ocp = ocp
            self._orbax = ocp.Checkpointer(ocp.CompositeCheckpointHandler())
        return self._orbax

    def steps(self) -> list[int]:
        """Iterations that have a checkpoint folder (intact or not), oldest first."""
        if not self.directory.is_dir():
            return []
        return sorted(int(p.name) for p in self.directory.iterdir() if p.name.isdigit() and p.is_dir())

    def problem(self, step: int) -> str | None:
        """What is wrong with checkpoint `step` (None: intact)."""
        if step not in self._intact:
            self._intact[step] = verify_checksums(self.directory / str(step))
        return self._intact[step]

    def latest(self) -> int | None:
        """The newest intact checkpoint."""
        return next((s for s in reversed(self.steps()) if self.problem(s) is None), None)

    def kept(self) -> str:
        """What a failed save leaves behind, in words."""
        try:
            step = self.latest()
        except OSError:
            step = None
        return (f"the last good checkpoint (iteration {step}) is kept in {self.directory}" if step is not None
                else "no earlier checkpoint exists")

    def _prepare(self) -> None:
        """Before the first save: remove what killed saves and deletions left behind."""
        if self._prepared:
            return
        self.directory.mkdir(parents=True, exist_ok=True)
        for p in self.directory.iterdir():
            if _ORBAX_TMP in p.name or p.name.startswith(_DELETING):
                shutil.rmtree(p, ignore_errors=True)
        self._prepared = True

    def _remove(self, step: int) -> None:
        target = self.directory / str(step)
        trash = self.directory / f"{_DELETING}{step}"
        os.replace(target, trash)  # never a half-deleted folder under a step's name
        shutil.rmtree(trash, ignore_errors=True)
        self._intact.pop(step, None)

    def set_aside(self, step: int) -> Path:
        """Move checkpoint `step` out of checkpoints/ (kept for inspection, never restored)."""
        dest = self.run_dir / CORRUPT_DIR / str(step)
        n = 1
        while dest.exists():
            dest, n = self.run_dir / CORRUPT_DIR / f"{step}.{n}", n + 1
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(self.directory / str(step), dest)
        self._intact.pop(step, None)
        return dest

    def save(self, iteration: int, state) -> None:
        """Save `state` as checkpoint `iteration`. A disk failure (full, read-only, no permission)
        removes the partial checkpoint, keeps the older ones, and raises DiskError."""
        step = int(iteration)
        step_dir = self.directory / str(step)
        try:
            self._prepare()
            if step_dir.exists():  # a leftover that was never intact (resume set it aside otherwise)
                self.set_aside(step)
            ckptr, ocp = self._checkpointer(), self._ocp
            items, manifest = to_saveable(state)
            ckptr.save(step_dir, args=ocp.args.Composite(
                state=ocp.args.StandardSave(items), manifest=ocp.args.JsonSave(manifest)))
            write_checksums(step_dir)
        except Exception as err:
            why = disk_error(err)
            if why is None:
                raise
            shutil.rmtree(step_dir, ignore_errors=True)
            for p in self.directory.glob(f"{step}{_ORBAX_TMP}*"):
                shutil.rmtree(p, ignore_errors=True)
            self._intact.pop(step, None)
            raise DiskError(f"saving checkpoint {step} failed: {why}; {self.kept()}") from None
        self._intact[step] = None
        self._prune()

    def _prune(self) -> None:
        """Keep the `keep` newest intact checkpoints; delete older ones and broken ones below them."""
        kept = 0
        for step in reversed(self.steps()):
            if kept < self.keep and self.problem(step) is None:
                kept += 1
                continue
            try:
                self._remove(step)
            except OSError as err:  # a deletion that fails costs disk space, not correctness
                self._log(f"could not delete old checkpoint {step}: {err}")

    def restore(self, template, iteration: int | None = None, *, set_aside_broken: bool = False):
        """(state, iteration) of the newest intact checkpoint (or `iteration`), shaped like
        `template`. Each newer broken checkpoint is reported in one line (and, with
        `set_aside_broken`, moved to corrupt_checkpoints/ so that its iteration can be saved
        again). CheckpointError when there is none or none is intact."""
        steps = self.steps() if iteration is None else [int(iteration)]
        if not steps:
            raise NoCheckpoint(f"no checkpoint in {self.directory}")
        broken: list[tuple[int, str]] = []
        for step in reversed(steps):
            reason = self.problem(step)
            if reason is None:
                try:
                    state = self._restore_step(step, template)
                except CheckpointIncompatible:
                    raise
                except Exception as err:  # intact files orbax still cannot read
                    reason = self._intact[step] = f"unreadable ({first_line(err)})"
                else:
                    break
            broken.append((step, reason))
        else:
            newest, why = broken[0]
            older = f"; the {len(broken) - 1} older one(s) are not intact either" if len(broken) > 1 else ""
            raise CheckpointError(f"{self.run_dir}: no intact checkpoint to resume from "
                                  f"(newest, {newest}: {why}{older})")
        for bad, why in broken:
            where = ""
            if set_aside_broken:
                where = f"; moved to {self.set_aside(bad)}"
            self._log(f"checkpoint {bad} of {self.run_dir} is not intact ({why}){where}; "
                      f"using checkpoint {step}")
        return state, step

    def _restore_step(self, step: int, template):
        ckptr = self._checkpointer()
        ocp = self._ocp
        step_dir = self.directory / str(step)
        manifest = ckptr.restore(step_dir, args=ocp.args.Composite(manifest=ocp.args.JsonRestore()))["manifest"]
        check_manifest(manifest, template)
        items, _ = to_saveable(template)
        abstract = jax.tree_util.tree_map(ocp.utils.to_shape_dtype_struct, items)
        restored = ckptr.restore(step_dir, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
        return from_saveable(restored, manifest, template)

    def _read_leaves(self, step: int | None, wanted: Callable[[str], bool]) -> tuple[int, dict[str, np.ndarray]]:
        """(iteration, {manifest path: array} of the leaves whose path is `wanted`) of checkpoint
        `step` (None: the newest intact one), read through its manifest without a template."""
        if step is None:
            step = self.latest()
            if step is None:
                raise CheckpointError(f"{self.run_dir}: no intact checkpoint")
        elif step not in self.steps():
            raise CheckpointError(f"{self.directory / str(step)}: no such checkpoint")
        elif (problem := self.problem(step)) is not None:
            raise CheckpointError(f"checkpoint {step} of {self.run_dir} is not intact ({problem})")
        ckptr, ocp = self._checkpointer(), self._ocp
        step_dir = self.directory / str(step)
        manifest = ckptr.restore(step_dir, args=ocp.args.Composite(manifest=ocp.args.JsonRestore()))["manifest"]
        saved = {f"leaf_{i:05d}": m for i, m in enumerate(manifest["leaves"])}
        # The whole state is read (orbax's partial restore differs between its versions).
        abstract = {k: jax.ShapeDtypeStruct(tuple(m["shape"]), np.dtype(m["dtype"]))
                    for k, m in saved.items() if int(np.prod(m["shape"]))}
        restored = ckptr.restore(step_dir, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract)))["state"]
        return step, {m["path"]: np.asarray(restored[k]) if k in restored else np.zeros(m["shape"], m["dtype"])
                      for k, m in saved.items() if wanted(m["path"])}

    def arrays(self, step: int | None = None) -> tuple[int, list[np.ndarray]]:
        """(iteration, every array of the newest intact checkpoint in manifest order), read
        through its manifest without a config: to compare two runs' whole training states."""
        step, leaves = self._read_leaves(step, lambda path: True)
        return step, [a for a in leaves.values() if a.size]

    def restore_part(self, template: Any, prefix: str, step: int | None = None) -> tuple[int, Any]:
        """(iteration, the part of the saved state at `prefix`, shaped like `template`): e.g. the
        policy's parameters (".params") without the env batch, optimizer or a training config's
        env. CheckpointIncompatible when the saved part is not that shape."""
        def in_part(path: str) -> bool:
            return path == prefix or path.startswith((prefix + "[", prefix + "."))

        step, saved = self._read_leaves(step, in_part)
        # The part as a checkpoint of its own, so the whole-state restore's check applies to it.
        manifest = {"leaves": [{"path": path[len(prefix):], "shape": list(a.shape), "dtype": str(a.dtype)}
                               for path, a in saved.items()]}
        items = {f"leaf_{i:05d}": a for i, a in enumerate(saved.values())}
        try:
            return step, from_saveable(items, manifest, template)
        except CheckpointIncompatible as err:
            raise CheckpointIncompatible(f"checkpoint {step} of {self.run_dir}, {prefix}: {err}") from None

    def close(self) -> None:
        if self._orbax is not None:
            self._orbax.close()
