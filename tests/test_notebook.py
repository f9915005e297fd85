"""The Colab notebook, executed top to bottom on the CPU with nbclient in its CI mode
(ICARUS_NOTEBOOK_CI=1: the `smoke` preset, 8 Track Alpha seeds of 300 steps, no pip install).

The notebook runs once per session (about 1.5 minutes on a 2-core CPU, less with a warm XLA
cache); the tests below check what each cell produced and what it left in the run directory.
"""

from __future__ import annotations

import json
import os
import sys
import time
import zipfile
from pathlib import Path

import pytest

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")
pytest.importorskip("ipykernel")

from icarus_jax.train.policy import pretrained_path  # noqa: E402
from icarus_jax.eval.grade import GRADE_STRINGS  # noqa: E402

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "icarus_jax_colab.ipynb"
CI_EPISODES = 8
MAX_NOTEBOOK_S = 360  # the whole test suite has to stay under 10 minutes on a 2-core CPU
HAS_PRETRAINED = (pretrained_path() / "policy.json").is_file()


def _code_cells(nb) -> dict:
    return {c["id"]: c for c in nb.cells if c.cell_type == "code"}


def _text(cell) -> str:
    """Everything a cell printed or displayed as text (streams, text/plain, html)."""
    parts = []
    for out in cell.outputs:
        if out.output_type == "stream":
            parts.append(out.text)
        elif out.output_type in ("display_data", "execute_result"):
            parts.extend(str(out.data.get(k, "")) for k in ("text/plain", "text/html"))
    return "".join(parts)


def _mimes(cell) -> set[str]:
    return {m for out in cell.outputs if out.output_type in ("display_data", "execute_result")
            for m in out.data}


# -- the committed file -------------------------------------------------------------------------


def test_committed_notebook_is_stripped_and_explained():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert code, "no code cells"
    for cell in code:
        assert cell.outputs == [] and cell.execution_count is None, f"cell {cell.id} has outputs"
    # every code cell follows a markdown cell that says what it does
    for prev, cell in zip(nb.cells, nb.cells[1:]):
        if cell.cell_type == "code":
            assert prev.cell_type == "markdown" and prev.source.strip(), f"cell {cell.id} is not explained"
    # the repo URL lives in one variable of the first code cell, which also sets MUJOCO_GL
    sources = "\n".join(c.source for c in code)
    assert sources.count("REPO_URL =") == 1 and "REPO_URL =" in code[0].source
    assert "MUJOCO_GL" in code[0].source
    assert all(len(c.source.splitlines()) <= 15 for c in code), "keep every cell short"


# -- the executed notebook ----------------------------------------------------------------------


@pytest.fixture(scope="module")
def executed(tmp_path_factory):
    from ipykernel.kernelspec import write_kernel_spec
    from jupyter_client.kernelspec import KernelSpecManager
    from jupyter_client.manager import AsyncKernelManager

    work = tmp_path_factory.mktemp("notebook")
    # A kernel spec for this very interpreter (the one icarus_jax is installed in).
    kernels = work / "kernels"
    write_kernel_spec(kernels / "icarus-notebook-test")
    km = AsyncKernelManager(kernel_name="icarus-notebook-test",
                            kernel_spec_manager=KernelSpecManager(kernel_dirs=[str(kernels)]))
    nb = nbformat.read(NOTEBOOK, as_version=4)
    run = work / "run"
    run.mkdir()
    cache = os.environ.get("ICARUS_JAX_CACHE", os.path.expanduser("~/.cache/icarus_jax/xla"))
    with pytest.MonkeyPatch.context() as mp:  # the kernel inherits this environment
        mp.setenv("ICARUS_NOTEBOOK_CI", "1")
        mp.setenv("JAX_COMPILATION_CACHE_DIR", cache)
        mp.setenv("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
        mp.setenv("PYTHONUNBUFFERED", "1")
        # The checkout under test, not whichever copy is installed (a worktree's own code).
        mp.setenv("PYTHONPATH", os.pathsep.join(filter(None, [str(NOTEBOOK.parents[1]), os.environ.get("PYTHONPATH")])))
        client = nbclient.NotebookClient(nb, km=km, timeout=600, resources={"metadata": {"path": str(run)}})
        t0 = time.monotonic()
        client.execute()  # raises CellExecutionError, with the traceback, if any cell fails
        wall = time.monotonic() - t0
    print(f"\nnotebook executed in {wall:.0f} s", file=sys.stderr)
    (run_dir,) = (run / "runs").glob("smoke-*")
    return {"nb": nb, "cells": _code_cells(nb), "work": run, "run_dir": run_dir, "wall_s": wall}


@pytest.mark.timeout(900)
def test_every_cell_ran_without_error_in_time(executed):
    for cell in executed["cells"].values():
        assert cell.execution_count is not None, f"cell {cell.id} did not run"
        assert not [o for o in cell.outputs if o.output_type == "error"], f"cell {cell.id} errored"
        assert "Traceback" not in _text(cell), f"cell {cell.id} printed a traceback"
    assert executed["wall_s"] < MAX_NOTEBOOK_S, f"notebook took {executed['wall_s']:.0f} s"


def test_setup_skips_install_and_shows_the_accelerator(executed):
    cells = executed["cells"]
    assert "skipping the install" in _text(cells["install"])
    assert "backend cpu" in _text(cells["accelerator"])


def test_pretrained_section(executed):
    cells = executed["cells"]
    evaluated, video = _text(cells["pretrained-eval"]), cells["pretrained-video"]
    if HAS_PRETRAINED:
        assert "completion rate" in evaluated and "per-gate reach" in evaluated
        assert any(g in evaluated for g in GRADE_STRINGS.values())
        assert {"text/html", "image/gif"} & _mimes(video)
    else:
        assert "No pretrained policy in this install" in evaluated
        assert "nothing to render" in _text(video)


def test_training_wrote_the_run_and_showed_live_curves(executed):
    run_dir, cells = executed["run_dir"], executed["cells"]
    lines = (run_dir / "metrics.jsonl").read_text().splitlines()
    config = json.loads((run_dir / "config.json").read_text())
    iterations = -(-config["total_steps"] // (config["num_envs"] * config["unroll_length"]))
    assert config["num_envs"] == 64 and len(lines) == iterations  # the smoke preset, every iteration
    results = json.loads((run_dir / "results.json").read_text())
    assert results["status"] == "finished"
    assert (run_dir / "policy" / "policy.json").is_file()
    train = cells["train"]
    assert "100.0%" in _text(train) and "finished:" in _text(train)  # the live progress line, updated
    assert "image/png" in _mimes(train)  # the live learning curves
    assert f"{iterations} iterations logged" in _text(cells["curves"])
    assert "image/png" in _mimes(cells["curves"])


def test_evaluation_kpis_grade_and_results_json(executed):
    cells, run_dir = executed["cells"], executed["run_dir"]
    table = _text(cells["kpis"])
    assert f"{CI_EPISODES} episodes" in table and "per-gate reach" in table
    (grade,) = [g for g in GRADE_STRINGS.values() if f"Grade: {g}" in table]
    (results,) = (run_dir / "policy").glob("eval_track_alpha_*.json")
    doc = json.loads(results.read_text())
    assert doc["kpis"]["grade"] == grade and grade[0] in "SABCD"
    assert doc["kpis"]["episodes"] == CI_EPISODES and len(doc["episodes"]) == CI_EPISODES


def test_plots_and_video_inline(executed):
    cells, run_dir = executed["cells"], executed["run_dir"]
    for name, file in (("gate-reach", "gate_reach.png"), ("trajectories", "trajectories.png")):
        assert "image/png" in _mimes(cells[name]) and (run_dir / file).stat().st_size > 0
    (clip,) = [p for p in run_dir.glob("flight.*") if p.suffix in (".mp4", ".gif")]
    assert clip.stat().st_size > 1000
    video = cells["video"]
    if clip.suffix == ".mp4":
        assert "<video" in _text(video)
    else:
        assert "image/gif" in _mimes(video)


def test_checkpoint_zip_holds_the_policy(executed):
    archive = executed["run_dir"] / "icarus_policy.zip"
    with zipfile.ZipFile(archive) as z:
        names = set(z.namelist())
    assert {"policy.json", "policy.msgpack"} <= names
