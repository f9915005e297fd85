"""The traced-program cache (icarus_jax/program_cache.py): a later process reads a traced program
back instead of tracing it, gets the same results, and anything it cannot read is traced again."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from icarus_jax import program_cache
from icarus_jax.program_cache import CachedProgram


@pytest.fixture
def cache(tmp_path, monkeypatch):
    folder = tmp_path / "traced"
    monkeypatch.setattr(program_cache, "cache_dir", lambda: folder)
    monkeypatch.setattr(program_cache, "_PROGRAMS", {})
    return folder


def _affine(scale):
    def f(tree):
        return {"y": tree["x"] * scale + 1.0, "n": tree["n"] + 1}
    return f


def _untraceable(tree):
    raise AssertionError("a program read back from disk must not be traced")


ARGS = {"x": jnp.arange(4.0), "n": jnp.int32(2)}


def test_a_second_program_reads_the_first_ones_file_and_is_not_traced(cache):
    first = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    out = first(ARGS)
    assert (first.traced, first.loaded) == (1, 0)
    assert len(list(cache.glob("toy-*" + program_cache.SUFFIX))) == 1
    # A new program object (as in a new process) with the same key: read back, never traced.
    second = CachedProgram(_untraceable, "toy", {"scale": 3.0}, donate=False)
    again = second(ARGS)
    assert (second.traced, second.loaded) == (0, 1)
    for got in (out, again):  # 3 * [0, 1, 2, 3] + 1, and 2 + 1
        np.testing.assert_array_equal(np.asarray(got["y"]), [1.0, 4.0, 7.0, 10.0])
        assert int(got["n"]) == 3
    assert second._cache_size() == 1


def test_another_key_or_argument_shape_is_traced_again(cache):
    CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)(ARGS)
    other = CachedProgram(_affine(2.0), "toy", {"scale": 2.0}, donate=False)
    np.testing.assert_array_equal(np.asarray(other(ARGS)["y"]), [1.0, 3.0, 5.0, 7.0])
    assert other.traced == 1
    wider = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    out = wider({"x": jnp.arange(5.0), "n": jnp.int32(0)})
    assert wider.traced == 1 and float(out["y"][4]) == 13.0
    assert len(list(cache.glob("toy-*"))) == 3


def test_a_damaged_file_is_traced_again_and_rewritten(cache):
    CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)(ARGS)
    (path,) = cache.glob("toy-*")
    path.write_bytes(path.read_bytes()[:100])  # a save cut short
    fresh = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    np.testing.assert_array_equal(np.asarray(fresh(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])
    assert (fresh.traced, fresh.loaded) == (1, 0)
    assert CachedProgram(_untraceable, "toy", {"scale": 3.0}, donate=False)(ARGS)["n"] == 3  # rewritten whole


def test_an_unwritable_cache_only_costs_the_trace(tmp_path, monkeypatch):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    monkeypatch.setattr(program_cache, "cache_dir", lambda: blocker / "traced")
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    np.testing.assert_array_equal(np.asarray(program(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])


def test_without_a_compilation_cache_it_is_plain_jit(monkeypatch, tmp_path):
    monkeypatch.setattr(program_cache, "cache_dir", lambda: None)
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=True)
    x = {"x": jnp.arange(4.0), "n": jnp.int32(2)}
    np.testing.assert_array_equal(np.asarray(program(x)["y"]), [1.0, 4.0, 7.0, 10.0])
    assert (program.traced, program.loaded) == (0, 0) and program._cache_size() == 1


def test_donated_arguments_are_consumed(cache):
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=True)
    x = {"x": jnp.arange(4.0), "n": jnp.int32(2)}
    program(x)
    # CPU may not reuse the buffer, but a donated argument is invalid after the call either way
    assert x["x"].is_deleted()


def test_same_name_and_key_in_one_process_share_one_program(cache):
    a = program_cache.cached_jit(_affine(3.0), "toy", {"scale": 3.0})
    b = program_cache.cached_jit(_untraceable, "toy", {"scale": 3.0})
    assert a is b
    assert program_cache.cached_jit(_affine(2.0), "toy", {"scale": 2.0}) is not a


def test_the_digest_is_stable_across_object_addresses():
    """MJX's static contact data prints with its object address; the digest must not see it."""
    treedef = jax.tree_util.tree_structure({"a": 1})
    leaves = [jnp.zeros(3)]
    d1 = program_cache.program_digest("p", {"k": 1}, treedef, leaves)
    assert d1 == program_cache.program_digest("p", {"k": 1}, treedef, leaves)
    assert d1 != program_cache.program_digest("p", {"k": 2}, treedef, leaves)
    assert d1 != program_cache.program_digest("p", {"k": 1}, treedef, [jnp.zeros(4)])
    assert program_cache._ADDRESS.sub("", "Contact[(<W object at 0x7f8880278>, <W object at 0x7f88802784f0>)]") \
        == "Contact[(<W object>, <W object>)]"


def test_the_code_digest_reads_the_packages_and_nothing_beside_them(tmp_path, monkeypatch):
    """The code digest changes with a package's files, and not with files beside the packages:
    a run written into runs/ of a source checkout (where icarus_jax's search path holds the
    checkout itself) must not make the next start trace every program again."""
    import importlib.util
    import shutil
    from pathlib import Path

    # A copy of the installed packages, laid out as a checkout is: icarus_jax/ beside envs/ etc.
    root = tmp_path / "checkout"
    for name in program_cache._PACKAGES:
        src = Path(importlib.util.find_spec(name).origin).parent
        shutil.copytree(src, root / name.split(".")[-1], ignore=shutil.ignore_patterns("__pycache__"))
    real_find_spec = importlib.util.find_spec

    def find_spec(name, *a):
        spec = real_find_spec(name, *a)
        if name in program_cache._PACKAGES:
            folder = root / name.split(".")[-1]
            spec = importlib.util.spec_from_file_location(
                name, folder / "__init__.py",
                submodule_search_locations=[str(folder)] + ([str(root)] if name == "icarus_jax" else []))
        return spec

    monkeypatch.setattr(importlib.util, "find_spec", find_spec)
    digest = program_cache.code_digest.__wrapped__
    before = digest()
    (root / "runs" / "default-1").mkdir(parents=True)
    (root / "runs" / "default-1" / "metrics.jsonl").write_text('{"iteration": 1}\n')
    (root / "notes.txt").write_text("beside the packages")
    assert digest() == before
    (root / "train" / "losses.py").write_text((root / "train" / "losses.py").read_text() + "\n# changed\n")
    assert digest() != before


def test_without_flatbuffers_the_program_is_kept_as_a_pickle(cache, monkeypatch):
    """jax.export's serialization needs the optional `flatbuffers` package, which a plain
    `pip install -e .` does not bring: the program is then kept as a pickle and still read back."""
    def no_flatbuffers(self, *a, **k):
        raise ImportError("Please install 'flatbuffers' in order to use Exported serialization")
    monkeypatch.setattr(jax.export.Exported, "serialize", no_flatbuffers)
    first = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    np.testing.assert_array_equal(np.asarray(first(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])
    second = CachedProgram(_untraceable, "toy", {"scale": 3.0}, donate=False)
    assert int(second(ARGS)["n"]) == 3 and second.loaded == 1


def test_a_program_that_cannot_be_kept_still_runs(cache, monkeypatch):
    monkeypatch.setattr(program_cache, "_encode", lambda exported: 1 / 0)
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    np.testing.assert_array_equal(np.asarray(program(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])
    assert not list(cache.glob("toy-*"))


def test_an_unkept_program_writes_nothing_and_is_the_same_xla_program(cache):
    """`exported_jit` (a custom env's chunk) keeps no file, and lowers to the module the kept
    program runs, so the compilation cache serves both."""
    unkept = program_cache.exported_jit(_affine(3.0), "toy")
    np.testing.assert_array_equal(np.asarray(unkept(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])
    assert not cache.exists() or not list(cache.iterdir())
    kept = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    kept(ARGS)
    leaves = jax.device_put(jax.tree_util.tree_leaves((ARGS,)), jax.devices()[0])
    (flat_a, _), = unkept._entries.values()
    (flat_b, _), = kept._entries.values()
    assert flat_a.lower(*leaves).as_text() == flat_b.lower(*leaves).as_text()


def _backend_compiles():
    """A counter of XLA compilations in this process from now on (JAX's own monitoring event)."""
    import jax.monitoring
    seen = []
    jax.monitoring.register_event_duration_secs_listener(
        lambda event, secs, **_: seen.append(event) if event.endswith("backend_compile_duration") else None)
    return seen


def test_compile_ahead_compiles_once_for_the_first_call_and_out_like_gives_its_shapes(cache):
    import threading

    calls = []
    compiles = _backend_compiles()

    def traced(tree):
        calls.append(threading.current_thread().name)
        return _affine(3.0)(tree)

    program = CachedProgram(traced, "toy", {"scale": 3.0}, donate=True)
    like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), ARGS)
    shapes = program.out_like(like)  # traced here, not compiled
    assert (shapes["y"].shape, shapes["y"].dtype, shapes["n"].dtype) == ((4,), jnp.float32, jnp.int32)
    assert calls == ["MainThread"] and program.traced == 1
    assert program.compile_ahead(like) and not program.compile_ahead(like)  # once only
    # The call waits for the compile under way and reuses it: one trace, one XLA compilation.
    out = program({"x": jnp.arange(4.0), "n": jnp.int32(2)})
    program._ahead.join()
    np.testing.assert_array_equal(np.asarray(out["y"]), [1.0, 4.0, 7.0, 10.0])
    assert int(out["n"]) == 3
    assert program.traced == 1 and len(calls) == 1
    # A fresh program compiled ahead on its thread: traced and compiled there; its call does
    # neither. (A scale no earlier run used: the persistent compilation cache cannot hold it.)
    scale = 2.0 + int.from_bytes(os.urandom(2), "little") / 65536
    fresh = CachedProgram(_affine(scale), "toy", {"scale": scale}, donate=False)
    assert fresh.compile_ahead(ARGS)
    fresh._ahead.join()
    before = len(compiles)
    assert fresh.traced == 1 and before >= 1
    np.testing.assert_allclose(np.asarray(fresh(ARGS)["y"]), scale * np.arange(4.0) + 1.0, rtol=1e-6)
    assert fresh.traced == 1 and len(compiles) == before


def test_compile_ahead_without_a_cache_starts_nothing(monkeypatch, tmp_path):
    monkeypatch.setattr(program_cache, "cache_dir", lambda: None)
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    assert program.out_like(ARGS) is None and not program.compile_ahead(ARGS)
    np.testing.assert_array_equal(np.asarray(program(ARGS)["y"]), [1.0, 4.0, 7.0, 10.0])


def test_compiled_runs_the_kept_program_without_compiling_at_its_calls(cache):
    compiles = _backend_compiles()
    like = jax.tree_util.tree_map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), ARGS)
    # A scale no earlier run used, so the persistent compilation cache cannot hold its program.
    scale = 4.0 + int.from_bytes(os.urandom(2), "little") / 65536
    run = CachedProgram(_affine(scale), "toy", {"scale": scale}, donate=False).compiled(like)
    before = len(compiles)
    assert before >= 1
    out = run({"x": np.arange(4.0, dtype=np.float32), "n": np.int32(2)})  # host arrays are put on the device
    np.testing.assert_allclose(np.asarray(out["y"]), scale * np.arange(4.0) + 1.0, rtol=1e-6)
    assert int(out["n"]) == 3 and len(compiles) == before
    # A second program object (a later process) reads the kept file back and is not traced.
    again = CachedProgram(_untraceable, "toy", {"scale": scale}, donate=False)
    np.testing.assert_array_equal(np.asarray(again.compiled(like)(ARGS)["y"]), np.asarray(out["y"]))
    assert (again.traced, again.loaded) == (0, 1)
    # Compiled for one set of shapes: other shapes or another tree are refused, never recompiled.
    with pytest.raises(TypeError):
        run({"x": jnp.arange(5.0), "n": jnp.int32(2)})
    with pytest.raises(TypeError, match="compiled for arguments"):
        run({"x": jnp.arange(4.0)})


def test_compiled_without_a_cache_is_jits_ahead_of_time_compile(monkeypatch):
    monkeypatch.setattr(program_cache, "cache_dir", lambda: None)
    program = CachedProgram(_affine(3.0), "toy", {"scale": 3.0}, donate=False)
    out = program.compiled(ARGS)(ARGS)
    np.testing.assert_array_equal(np.asarray(out["y"]), [1.0, 4.0, 7.0, 10.0])
    assert (program.traced, program.loaded) == (0, 0)
