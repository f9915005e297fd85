"""Process setup for the command-line tools: JAX's persistent compilation cache, threefry's CPU form, and a quiet MJX import.

`configure()` is called by each CLI's `main()` before anything heavy is imported:

- **Compilation cache.** Compiled XLA programs are kept on disk, so a second run with the same
  shapes starts without recompiling. Where: `$ICARUS_JAX_CACHE` if set, else
  `$XDG_CACHE_HOME/icarus_jax/xla`, else `~/.cache/icarus_jax/xla`. Every program is kept,
  the small ones too: a start builds about a hundred of them (parameter and state set-up, the
  optimizer), and reading each back costs less than compiling it (a warm start of a tiny run on
  a 2-core CPU: 14 s instead of 22 s). A cache directory the user gave JAX already (the
  `JAX_COMPILATION_CACHE_DIR` environment variable or `jax.config`) is left as it is.
  Switch it off with `ICARUS_JAX_NO_COMPILE_CACHE=1`.
- **Threefry on the CPU.** JAX lowers its random-number hash (threefry2x32) for the CPU as a
  five-trip loop, to keep programs small; XLA's CPU compiler vectorizes that loop body slowly
  (about 1.7 s per batched random draw on a 2-core CPU, against 0.1 s for the straight-line
  form), and the env draws at a few dozen sites. `configure()` gives the CPU JAX's own
  straight-line form, the one every other backend compiles: the same hash, so every random
  number is the same. (The compiled program around it changes, so XLA may round other float
  operations differently in the last bit, as any change of a program may: docs/reproducibility.md.)
  Where this JAX's internals differ, its default stays.
- **MJX's import.** `from mujoco import mjx` prints "Failed to import warp: ..." and "Failed to
  import mujoco_warp: ..." when the optional Warp backend is not installed (it is not needed
  here). Exactly those lines are dropped; anything else printed during that import is passed on.
- **No OpenGL for commands that never render.** With `MUJOCO_GL` unset, importing MuJoCo on
  Linux loads GLFW, and GLFW starts a Python child process to read its library's version. The
  training and export commands draw nothing, so `configure(gl=False)` imports MuJoCo with
  `MUJOCO_GL=disable` (then unsets it again): no child at start-up, whose output a Ctrl-C or a
  kill at that moment would turn into a stray traceback. A `MUJOCO_GL` the user set is kept.

`start_backend()`, called by the training CLI before `configure()`, starts JAX's backend on a
thread and puts a first small array on the device there, while the main thread imports MuJoCo,
MJX, Brax and the rest: on a GPU host the backend's start and the first host-to-device transfer
(which sets up that path) took about 2 s that the imports now hide (one H200, 2026-12-24:
launch to a first array on the device 4.94 s against 6.99 s, `bench.import_overlap`).
"""

from __future__ import annotations

import contextlib
import io
import os
import sys
import threading
from pathlib import Path

NO_CACHE_ENV = "ICARUS_JAX_NO_COMPILE_CACHE"
CACHE_DIR_ENV = "ICARUS_JAX_CACHE"
MIN_COMPILE_TIME_S = 0.0  # keep every compiled program (see above)
# What mujoco/mjx/warp/__init__.py prints when Warp is absent.
_WARP_LINES = ("Failed to import warp:", "Failed to import mujoco_warp:")


def default_cache_dir() -> Path:
    """Where compiled programs go unless the user said otherwise."""
    if os.environ.get(CACHE_DIR_ENV):
        return Path(os.environ[CACHE_DIR_ENV]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "icarus_jax" / "xla"


_BACKEND: list[threading.Thread] = []


def start_backend() -> None:
    """Start JAX's backend and put a first array on the default device, on a thread (see the
    module docstring); the main thread's first use waits for it (JAX's own lock). Once per
    process. Any error is left to that first use to report. The thread is not a daemon, so a
    process that exits at once (a bad flag) still lets it finish first."""
    if _BACKEND:
        return
    # jax and numpy are imported here, not on the thread: two threads importing numpy at once can fail.
    import jax
    import numpy as np

    def first_transfer():
        try:
            jax.device_put(np.zeros(4, np.int32)).block_until_ready()
        except Exception:
            pass

    _BACKEND.append(threading.Thread(target=first_transfer, name="icarus-backend"))
    _BACKEND[0].start()


def configure(compile_cache: bool = True, gl: bool = True) -> Path | None:
    """Set up this process (see the module docstring); returns the cache directory in use, if any.

    `gl=False` for a command that never renders (MuJoCo is imported without OpenGL). Call it
    before the first compilation. Safe to call more than once."""
    import_mjx_quietly(gl=gl)
    unroll_threefry_on_cpu()
    return enable_compile_cache() if compile_cache else None


def unroll_threefry_on_cpu() -> bool:
    """Compile threefry2x32 for the CPU in JAX's straight-line form (see the module docstring);
    True if it is in place. Safe to call more than once; every random value stays the same."""
    try:
        from jax._src.interpreters import mlir
        from jax._src.random import threefry2x32 as threefry
        rule, primitive = threefry._threefry2x32_lowering_rule, threefry.threefry2x32_p
    except (ImportError, AttributeError):  # another JAX layout: keep its own lowering
        return False
    mlir.register_lowering(primitive, rule, platform="cpu")
    return True


def enable_compile_cache() -> Path | None:
    """Turn on JAX's persistent compilation cache unless switched off or set by the user."""
    if os.environ.get(NO_CACHE_ENV, "").strip().lower() not in ("", "0", "false", "no"):
        return None
    import jax
    current = jax.config.jax_compilation_cache_dir
    if current:  # the user's own setting (or an earlier call) wins
        return Path(current)
    path = default_cache_dir()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError:
        return None  # an unwritable home: run without a cache rather than fail
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", MIN_COMPILE_TIME_S)
    return path


def import_mjx_quietly(gl: bool = True) -> None:
    """Import `mujoco.mjx` with its two Warp-absent lines dropped and nothing else changed; with
    `gl=False` and no `MUJOCO_GL` set, MuJoCo without an OpenGL backend (see the module docstring)."""
    if "mujoco.mjx" in sys.modules:
        return
    no_gl = not gl and "MUJOCO_GL" not in os.environ and "mujoco" not in sys.modules
    captured = io.StringIO()
    try:
        if no_gl:
            os.environ["MUJOCO_GL"] = "disable"  # read once, when MuJoCo is first imported
        with contextlib.redirect_stdout(captured):
            from mujoco import mjx  # noqa: F401
    finally:
        if no_gl:
            os.environ.pop("MUJOCO_GL", None)
        sys.stdout.write(drop_warp_lines(captured.getvalue()))
        sys.stdout.flush()


def drop_warp_lines(text: str) -> str:
    """`text` without the lines MJX prints when Warp is not installed."""
    return "".join(line for line in text.splitlines(keepends=True) if not line.startswith(_WARP_LINES))
