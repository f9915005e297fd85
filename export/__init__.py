"""Export a trained policy for flight outside the simulator: ONNX, dependency-free C99, the
observation/action interface as JSON, and a NumPy reference of the observation builder.

`python -m icarus_jax.export RUN_OR_CHECKPOINT --onnx policy.onnx --c policy_c/` (see `cli`).
"""
