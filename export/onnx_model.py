"""The policy as ONNX through jax2onnx, and its check with onnxruntime.

The graph is `tanh(mean(obs))` traced from the JAX policy itself (Gemm and Tanh nodes, the
weights as float32 initializers), input `obs` (B, 73) float32, output `action` (B, 4).
Both packages are the optional `export` extra; the C export never imports them.

The conversion runs in a child process (`python -m icarus_jax.export.onnx_model`): loading its
plugins, jax2onnx 0.17 replaces `jax.numpy` functions for the rest of the process (`jnp.cumsum`
then refuses a positional axis, which the course builder uses), so the caller's JAX stays
untouched only if jax2onnx is never imported there.
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from icarus_jax.export.weights import OBS_SIZE, Layer, numpy_policy

INPUT_NAME, OUTPUT_NAME = "obs", "action"
OPSET = 17  # onnxruntime 1.12+ and most embedded runtimes read it


class OnnxExportError(RuntimeError):
    """jax2onnx failed in the child process."""


def missing_packages() -> list[str]:
    """The export extra's packages that ONNX export needs and this install lacks."""
    return [m for m in ("jax2onnx", "onnx") if importlib.util.find_spec(m) is None]


def onnx_bytes(source: str | os.PathLike, doc: dict[str, str]) -> bytes:
    """Serialized ONNX model of the policy at `source`, with `doc` as metadata properties."""
    import icarus_jax

    env = dict(os.environ, JAX_PLATFORMS="cpu")  # the conversion needs no accelerator
    # The child imports icarus_jax from where this process did (a checkout or an install).
    package_root = str(Path(icarus_jax.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join([package_root] + [p for p in [env.get("PYTHONPATH")] if p])
    with tempfile.TemporaryDirectory(prefix="icarus_onnx_") as tmp:
        out = Path(tmp) / "policy.onnx"
        run = subprocess.run([sys.executable, "-m", "icarus_jax.export.onnx_model", os.fspath(source),
                              str(out), json.dumps(doc)], env=env, capture_output=True, text=True)
        if run.returncode != 0 or not out.is_file():
            tail = [line for line in run.stderr.strip().splitlines() if line.strip()][-1:] or ["no output"]
            raise OnnxExportError(f"jax2onnx failed (exit {run.returncode}): {tail[0]}")
        return out.read_bytes()


def _convert(source: str, out: str, doc: dict[str, str]) -> None:
    """In the child: trace the loaded policy with jax2onnx and write the model to `out`."""
    import onnx
    from jax2onnx import to_onnx

    from icarus_jax.export.weights import load

    policy_fn, params, _ = load(source)
    model = to_onnx(lambda obs: policy_fn(params, obs), inputs=[("B", OBS_SIZE)], model_name="icarus_policy",
                    opset=OPSET, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
    onnx.helper.set_model_props(model, doc)
    onnx.checker.check_model(model)
    Path(out).write_bytes(model.SerializeToString())


def run_onnx(model: bytes, obs: np.ndarray) -> np.ndarray:
    """Actions (N, 4) from onnxruntime for observations (N, 73)."""
    import onnxruntime as ort

    session = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    return session.run([OUTPUT_NAME], {INPUT_NAME: np.asarray(obs, np.float32)})[0]


def check_onnx(model: bytes, layers: list[Layer], n: int = 256) -> float | None:
    """Max |onnxruntime - NumPy policy| on `n` fixed observations, or None without onnxruntime."""
    if importlib.util.find_spec("onnxruntime") is None:
        return None
    obs = np.random.default_rng(1).uniform(-1.5, 1.5, (n, OBS_SIZE)).astype(np.float32)
    return float(np.max(np.abs(run_onnx(model, obs) - numpy_policy(layers, obs))))


if __name__ == "__main__":
    _convert(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))
