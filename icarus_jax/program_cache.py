"""Traced programs kept on disk, so that a second start of the same run skips Python tracing.

JAX's persistent compilation cache (`runtime.enable_compile_cache`) keeps compiled XLA programs,
but it is keyed on the traced program: every process still traces the training chunk and the
env's reset in Python before it can look the compiled program up, and on a CPU that tracing is
most of a warm start. `cached_jit(fn, name, key)` is `jax.jit(fn)` whose traced program
(`jax.export`'s serialized StableHLO) is kept in `<compilation cache>/traced/`; a later process
with the same key, code and argument shapes reads it back instead of tracing `fn`, and the
compilation cache then finds its compiled program.

The file's name is a digest of everything the traced program depends on:
- `key`: what the caller's closure depends on (the run's config, a track file's bytes);
- the source and data files of the icarus_jax package, and the versions of JAX, jaxlib, MuJoCo,
  MJX, Flax, Optax, Brax and NumPy;
- the backend, its devices and the JAX settings that change tracing (x64, matmul precision, PRNG);
- the arguments' tree structure, shapes and dtypes.
A file that cannot be read back is traced again and rewritten; nothing here can fail a run.
The cache is on exactly when the compilation cache is (off with `ICARUS_JAX_NO_COMPILE_CACHE=1`).
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import importlib.metadata
import importlib.util
import json
import os
import pickle
import re
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax

FORMAT = 1  # bump when the file layout changes
SUFFIX = ".jaxprog"
_PACKAGES = ("icarus_jax", "icarus_jax.envs", "icarus_jax.train", "icarus_jax.eval", "icarus_jax.export")
_VERSIONED = ("jax", "jaxlib", "mujoco", "mujoco-mjx", "flax", "optax", "brax", "numpy")
_FLAGS = ("jax_enable_x64", "jax_default_matmul_precision", "jax_default_prng_impl",
          "jax_threefry_partitionable", "jax_numpy_rank_promotion", "jax_numpy_dtype_promotion")


def cache_dir() -> Path | None:
    """Where traced programs go: `traced/` inside the compilation cache in use, if any."""
    current = jax.config.jax_compilation_cache_dir
    return Path(current) / "traced" if current else None


@functools.lru_cache(maxsize=1)
def code_digest() -> str:
    """A digest of the package's files (sources and data) and of the libraries' versions."""
    h = hashlib.sha256()
    for name in _PACKAGES:
        spec = importlib.util.find_spec(name)
        # Each package's own folder, not every entry of its search path: in a source checkout
        # icarus_jax's path holds the checkout itself (icarus_jax/__init__.py), whose runs/,
        # .git and the rest would change the digest with every run written there.
        for root in [Path(spec.origin).parent] if spec and spec.origin else []:
            for path in sorted(root.rglob("*")):
                if path.is_file() and "__pycache__" not in path.parts and path.suffix != ".pyc":
                    h.update(str(path.relative_to(root)).encode())
                    h.update(path.read_bytes())
    for dist in _VERSIONED:
        try:
            h.update(f"{dist}={importlib.metadata.version(dist)}".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{dist}=absent".encode())
    return h.hexdigest()


def _avals(leaves: list) -> list:
    """(shape, dtype, weak type) of arrays, or of the ShapeDtypeStructs standing for them."""
    avals = [x if isinstance(x, jax.ShapeDtypeStruct) else jax.typeof(x) for x in leaves]
    return [(tuple(a.shape), str(a.dtype), bool(a.weak_type)) for a in avals]


def _committed_like(leaves: list) -> list:
    """Abstract stand-ins for `leaves` as `CachedProgram` passes them: committed to device 0."""
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    return [jax.ShapeDtypeStruct(x.shape, x.dtype, weak_type=bool(getattr(x, "weak_type", False)),
                                 sharding=device) for x in leaves]


# Static data in a tree (MJX's contact metadata) prints with its object's address, which differs
# between processes; what it holds follows from the code and the key.
_ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


def program_digest(name: str, key: Any, treedef: Any, leaves: list) -> str:
    """The file name's digest (see the module docstring)."""
    devices = jax.devices()
    doc = {"format": FORMAT, "name": name, "key": key, "code": code_digest(),
           "backend": [jax.default_backend(), devices[0].device_kind, len(devices)],
           "flags": [str(getattr(jax.config, f, None)) for f in _FLAGS],
           "tree": _ADDRESS.sub("", str(treedef)), "avals": _avals(leaves)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:32]


class CachedProgram:
    """`jax.jit(fn)` (every argument donated when `donate`) with its traced program on disk."""

    def __init__(self, fn: Callable, name: str, key: Any, donate: bool, keep: bool = True):
        self.fn, self.name, self.key, self.donate, self.keep = fn, name, key, donate, keep
        self._entries: dict[Any, tuple[Callable, list]] = {}  # input treedef -> (flat jit, [out treedef])
        self._plain: Callable | None = None
        self.loaded = 0  # programs read back from disk (the tests and bench.startup read these)
        self.traced = 0
        # Held while an entry is built and while `compile_ahead` compiles: a call waits for a
        # compile already under way instead of starting a second one.
        self._lock = threading.RLock()
        self._ahead: threading.Thread | None = None
        # Set once `compile_ahead` has traced (or read back) and lowered its program, or failed:
        # what is left is XLA's compile, which releases the GIL.
        self.lowered_ahead = threading.Event()

    def __call__(self, *args):
        if cache_dir() is None:  # no cache in use: exactly jax.jit
            return self._plain_jit(len(args))(*args)
        leaves, treedef = jax.tree_util.tree_flatten(args)
        # An exported program's results are committed to its device; committing every argument
        # too gives a state from the host (a resume) and one from a previous call one signature,
        # so the program compiles once. Arrays already there are not copied.
        leaves = jax.device_put(leaves, jax.devices()[0])
        flat, out_treedef = self._entry(treedef, leaves)
        out = flat(*leaves)  # a plain jit's first call fills its out_treedef box
        return jax.tree_util.tree_unflatten(out_treedef[-1], out)

    def _entry(self, treedef: Any, leaves: list) -> tuple[Callable, list]:
        with self._lock:
            entry = self._entries.get(treedef)
            if entry is None:
                entry = self._entries[treedef] = self._build(treedef, leaves)
            return entry

    def _plain_jit(self, n: int) -> Callable:
        """`jax.jit(fn)` itself, for `n` arguments (what runs while no cache is in use)."""
        if self._plain is None:
            self._plain = jax.jit(self.fn, donate_argnums=tuple(range(n)) if self.donate else ())
        return self._plain

    def _abstract_entry(self, args_like: tuple) -> tuple[Any, list, Callable, list]:
        """(input treedef, abstract leaves committed to device 0, flat jit, [out treedef]) for
        arguments shaped like `args_like`: the entry traced or read back, nothing compiled."""
        leaves, treedef = jax.tree_util.tree_flatten(args_like)
        abstract = _committed_like(leaves)
        return (treedef, abstract, *self._entry(treedef, abstract))

    def out_like(self, *args) -> Any:
        """The results' shapes and dtypes for `args` (ShapeDtypeStructs), without compiling: the
        program is traced (or read back from disk), not run. None while no cache is in use."""
        if cache_dir() is None:
            return None
        _, abstract, flat, out_treedef = self._abstract_entry(args)
        return jax.tree_util.tree_unflatten(out_treedef[-1], jax.eval_shape(flat, *abstract))

    def compile_ahead(self, *args_like) -> bool:
        """Start tracing and compiling for arguments shaped like `args_like` (arrays or
        ShapeDtypeStructs: only their shapes are read) on a thread, so the host can do other
        work meanwhile; the first call with such arguments waits for it and then runs without
        compiling. A failure here is silent: that call then compiles as it always does. False
        (nothing started) while no cache is in use or once started. `lowered_ahead` is set when
        its Python part (tracing or reading back, lowering) is done."""
        if cache_dir() is None or self._ahead is not None:
            return False
        started = threading.Event()

        def work():
            with self._lock:
                started.set()
                try:  # jit's own caches keep the executable for the first call
                    _, abstract, flat, _ = self._abstract_entry(args_like)
                    lowered = flat.lower(*abstract)
                    self.lowered_ahead.set()
                    lowered.compile()
                except Exception:
                    pass
                finally:
                    self.lowered_ahead.set()

        self._ahead = threading.Thread(target=work, daemon=True, name=f"icarus-compile-{self.name}")
        self._ahead.start()
        started.wait()  # the lock is held before any call can take it
        return True

    def compiled(self, *args_like) -> Callable:
        """This program compiled here and now for arguments shaped like `args_like` (arrays or
        ShapeDtypeStructs: only their shapes are read): a function of such arguments that runs it
        without compiling, for a caller that compiles on its own thread (the periodic evaluator).
        Its traced form comes from disk or is traced and kept, as a call's would; with no cache in
        use it is `jax.jit(fn)` compiled ahead of time."""
        if cache_dir() is None:
            return self._plain_jit(len(args_like)).lower(*args_like).compile()
        treedef, abstract, flat, out_treedef = self._abstract_entry(args_like)
        executable = flat.lower(*abstract).compile()
        device = jax.devices()[0]

        def run(*args):
            arg_leaves, arg_treedef = jax.tree_util.tree_flatten(args)
            if arg_treedef != treedef:
                raise TypeError(f"{self.name}: compiled for arguments {treedef}, called with {arg_treedef}")
            return jax.tree_util.tree_unflatten(out_treedef[-1], executable(*jax.device_put(arg_leaves, device)))
        return run

    def _cache_size(self) -> int:
        """Compiled programs, as `jax.jit(...)._cache_size()` counts them."""
        plain = self._plain._cache_size() if self._plain is not None else 0
        return plain + sum(flat._cache_size() for flat, _ in self._entries.values())

    def _jit(self, fn: Callable, n: int) -> Callable:
        def program(*flat_args):
            return fn(*flat_args)
        program.__name__ = program.__qualname__ = self.name  # what JAX's logs and profiles call it
        return jax.jit(program, donate_argnums=tuple(range(n)) if self.donate else ())

    def _build(self, treedef: Any, leaves: list) -> tuple[Callable, Any]:
        path = None
        if self.keep:
            digest = program_digest(self.name, self.key, treedef, leaves)
            path = cache_dir() / f"{self.name}-{digest}{SUFFIX}"
            try:
                doc = pickle.loads(path.read_bytes())
                exported = _decode(doc)
                self.loaded += 1
                return self._jit(exported.call, len(leaves)), [doc["out_treedef"]]
            except Exception:  # absent, partial or from another layout: trace it again
                pass
        out_treedef = []

        def flat_fn(*flat_args):
            out = self.fn(*jax.tree_util.tree_unflatten(treedef, flat_args))
            out_leaves, out_tree = jax.tree_util.tree_flatten(out)
            out_treedef.append(out_tree)
            return out_leaves
        flat_fn.__name__ = flat_fn.__qualname__ = self.name

        self.traced += 1
        try:
            exported = jax.export.export(jax.jit(flat_fn))(*leaves)
        except Exception:  # a program jax.export cannot hold: run it as a plain jit
            out_treedef.clear()
            return self._jit(flat_fn, len(leaves)), out_treedef
        if path is not None:
            try:
                _write(path, {**_encode(exported), "out_treedef": out_treedef[0]})
            except Exception:  # not serializable in this JAX: it still runs, only not kept
                pass
        # The program that runs is the exported one, on a cold start as on a warm one.
        return self._jit(exported.call, len(leaves)), out_treedef


def _encode(exported: Any) -> dict:
    """jax.export's own serialization; without its optional `flatbuffers` package, a pickle of
    the Exported (its derivative rule left out: training never differentiates through it)."""
    try:
        return {"encoding": "jax.export", "exported": bytes(exported.serialize())}
    except ImportError:
        return {"encoding": "pickle", "exported": pickle.dumps(dataclasses.replace(exported, _get_vjp=None))}


def _decode(doc: dict) -> Any:
    if doc["encoding"] == "pickle":
        return pickle.loads(doc["exported"])
    return jax.export.deserialize(bytearray(doc["exported"]))


def _write(path: Path, doc: dict) -> None:
    """Write atomically (a reader sees the whole file or none); an unwritable cache is skipped."""
    tmp = None
    try:
        blob = pickle.dumps(doc)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
        with os.fdopen(fd, "wb") as f:
            f.write(blob)
        os.replace(tmp, path)
    except Exception:  # a full disk, a read-only cache, an unpicklable tree: run without it
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def exported_jit(fn: Callable, name: str, *, donate: bool = False) -> CachedProgram:
    """`jax.jit(fn)` run through `jax.export` as `cached_jit`'s programs are, but not kept: for
    callers whose closure no key describes (a custom env). Its XLA program is the same as the
    kept one's for the same function, so the compilation cache serves both."""
    return CachedProgram(fn, name, None, donate, keep=False)


_PROGRAMS: dict[str, CachedProgram] = {}  # one per name and key in this process
_MAX_PROGRAMS = 32


def cached_jit(fn: Callable, name: str, key: Any, *, donate: bool = False) -> CachedProgram:
    """`jax.jit(fn)` whose traced program is kept on disk while the compilation cache is on.

    `name` names the program's files; `key` (JSON-able) must change whenever what `fn` closes
    over changes (the code and the arguments' shapes are in the digest already). Within a
    process the same name and key give the same program, compiled once (a seed sweep builds
    each seed's initial state with it)."""
    ident = json.dumps([name, key, donate], sort_keys=True, default=str)
    program = _PROGRAMS.get(ident)
    if program is None:
        if len(_PROGRAMS) >= _MAX_PROGRAMS:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        program = _PROGRAMS[ident] = CachedProgram(fn, name, key, donate)
    return program
