"""`python -m icarus_jax.export`: write a trained policy out for flight outside the simulator.

    python -m icarus_jax.export runs/my_run --onnx policy.onnx --c policy_c/
    python -m icarus_jax.export --pretrained --c policy_c/

`--c DIR` writes icarus_policy.h and icarus_policy.c (C99, weights as static const float) into
DIR; `--onnx FILE.onnx` writes the ONNX model (needs the `export` extra: jax2onnx, onnx,
onnxruntime). Every folder written to also gets icarus_interface.json (observation layout,
action semantics, EMA alpha, control rate) and icarus_obs.py (the observation builder and EMA
filter in NumPy). Bad input gets one line on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path

from icarus_jax.errors import CliError, OneLineParser, check_run_target, run_cli
from icarus_jax.runtime import configure

PROG = "python -m icarus_jax.export"
REFERENCE_FILE = "icarus_obs.py"


def build_parser() -> argparse.ArgumentParser:
    p = OneLineParser(prog=PROG, description="Export the deterministic policy (tanh of the mean) to ONNX "
                      "and/or dependency-free C99, with its interface as JSON and a NumPy observation builder.")
    p.add_argument("target", nargs="?", metavar="RUN_OR_CHECKPOINT",
                   help="a training run directory, its best/ or policy/ folder, a policy file, or a training "
                   "checkpoint (RUN/checkpoints/ITERATION; a run with no policy folder yet: its newest)")
    p.add_argument("--pretrained", action="store_true", help="export the policy shipped in the package")
    p.add_argument("--onnx", metavar="FILE.onnx", help="write the ONNX model here")
    p.add_argument("--c", metavar="DIR", dest="c_dir", help="write icarus_policy.h/.c into this folder")
    return p


def _writable_dir(path: Path, what: str) -> None:
    """Refuse an output folder that cannot be made: a file in the way, or a read-only ancestor."""
    probe = path
    while not probe.exists():
        probe = probe.parent
    if not probe.is_dir():
        raise CliError(f"{what} {path}: {probe} is a file, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise CliError(f"{what} {path}: {probe} is not writable")


def _check_args(args: argparse.Namespace) -> None:
    if (args.target is not None) == bool(args.pretrained):
        raise CliError("give exactly one of RUN_OR_CHECKPOINT or --pretrained")
    if args.onnx is None and args.c_dir is None:
        raise CliError("nothing to write: give --onnx FILE.onnx and/or --c DIR")
    check_run_target(args.target)
    if args.onnx is not None:
        onnx_path = Path(args.onnx)
        if onnx_path.suffix.lower() != ".onnx":
            raise CliError(f"--onnx {args.onnx}: unknown format {onnx_path.suffix or '(none)'!r}; "
                           "the path must end in .onnx")
        if onnx_path.is_dir():
            raise CliError(f"--onnx {args.onnx}: is a folder; give a file name ending in .onnx")
        _writable_dir(onnx_path.parent, "--onnx")
        from icarus_jax.export.onnx_model import missing_packages
        missing = missing_packages()
        if missing:
            raise CliError(f"--onnx needs {', '.join(missing)}: pip install -e \".[export]\" "
                           "(or pip install jax2onnx onnxruntime)")
    if args.c_dir is not None:
        c_dir = Path(args.c_dir)
        if c_dir.exists() and not c_dir.is_dir():
            raise CliError(f"--c {args.c_dir}: is a file, not a folder")
        _writable_dir(c_dir, "--c")


def main(argv: Sequence[str] | None = None) -> int:
    """The CLI; returns the exit status."""
    return run_cli(PROG, build_parser(), _run, argv)


def _run(args: argparse.Namespace) -> int:
    _check_args(args)
    configure(gl=False)  # compilation cache, quiet MJX import (no OpenGL): loading a policy imports the env
    from icarus_jax.train.policy import pretrained_path
    from icarus_jax.runfiles import atomic_write
    from icarus_jax.export import c_code, interface, weights

    source = str(pretrained_path()) if args.pretrained else args.target
    label = "the pretrained policy shipped in icarus_jax" if args.pretrained else args.target
    try:
        policy_fn, params, meta = weights.load(source)
        layers = weights.policy_layers(params)
        weights.check_layers(policy_fn, params, layers)
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CliError(f"cannot export a policy: {err}") from err
    sizes = [weights.OBS_SIZE] + [int(b.shape[0]) for _, b in layers]
    action_mode = (meta.get("config") or {}).get("action_mode", "ctbr")
    description = f"Policy: {label}, iteration {meta.get('iteration', '?')}, action mode {action_mode!r}."
    description = " ".join(description.replace("*/", "* /").split())  # one line, safe in C comments

    written: list[Path] = []

    def write(path: Path, data: bytes) -> None:
        try:
            atomic_write(path, data)
        except OSError as err:
            raise CliError(f"cannot write {path}: {err.strerror or err}") from err
        written.append(path)

    folders: dict[Path, dict[str, str]] = {}
    if args.c_dir is not None:
        c_dir = Path(args.c_dir)
        c_code.write_c(c_dir, layers, description, write)
        folders.setdefault(c_dir, {}).update(c_header=c_code.HEADER, c_source=c_code.SOURCE)
    if args.onnx is not None:
        from icarus_jax.export import onnx_model
        onnx_path = Path(args.onnx)
        try:
            model = onnx_model.onnx_bytes(source, {
                "icarus_interface": interface.INTERFACE_FILE, "action_mode": action_mode,
                "description": description})
        except onnx_model.OnnxExportError as err:
            raise CliError(str(err)) from err
        diff = onnx_model.check_onnx(model, layers)
        if diff is not None and not diff <= 1e-5:
            raise CliError(f"the ONNX model differs from the policy by {diff:.2e} (onnxruntime): not written")
        write(onnx_path, model)
        folders.setdefault(onnx_path.parent, {}).update(onnx=onnx_path.name)
        if diff is not None:
            print(f"onnxruntime matches the policy to {diff:.1e}")
    ref_text = interface.render_reference(interface.reference_constants(action_mode), description)
    for folder, files in folders.items():
        files = {**files, "interface": interface.INTERFACE_FILE, "numpy_reference": REFERENCE_FILE}
        doc = interface.interface_document(meta, sizes, files, label)
        write(folder / interface.INTERFACE_FILE, (json.dumps(doc, indent=2) + "\n").encode())
        write(folder / REFERENCE_FILE, ref_text.encode())
    for path in written:
        print(f"wrote {path} ({path.stat().st_size} bytes)")
    return 0
