"""The policy as ONNX through jax2onnx, and its check with onnxruntime.

The graph is `tanh(mean(obs))` traced from the JAX policy itself (Gemm and Tanh nodes, the
weights as float32 initializers), input `obs` (B, 73) float32, output `action` (B, 4).
Both packages are the optional `export` extra; the C export never imports them.
"""

from __future__ import annotations

import importlib.util
from typing import Any, Callable

import numpy as np

from icarus_jax.export.weights import OBS_SIZE, Layer, numpy_policy

INPUT_NAME, OUTPUT_NAME = "obs", "action"
OPSET = 17  # onnxruntime 1.12+ and most embedded runtimes read it


def missing_packages() -> list[str]:
    """The export extra's packages that ONNX export needs and this install lacks."""
    return [m for m in ("jax2onnx", "onnx") if importlib.util.find_spec(m) is None]


def onnx_bytes(policy_fn: Callable, params: Any, doc: dict[str, str]) -> bytes:
    """Serialized ONNX model of the deterministic policy, with `doc` as metadata properties."""
    import onnx
    from jax2onnx import to_onnx

    model = to_onnx(lambda obs: policy_fn(params, obs), inputs=[("B", OBS_SIZE)], model_name="icarus_policy",
                    opset=OPSET, input_names=[INPUT_NAME], output_names=[OUTPUT_NAME])
    onnx.helper.set_model_props(model, doc)
    onnx.checker.check_model(model)
    return model.SerializeToString()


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
