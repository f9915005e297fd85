"""The data-parallel training step over a Mesh matches the single-device step (4 CPU devices)."""

import json
import os
import subprocess
import sys
from pathlib import Path


def test_sharded_step_matches_single_device():
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_PLATFORMS="cpu")
    script = Path(__file__).with_name("sharded_check.py")
    out = subprocess.run([sys.executable, str(script)], env=env, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["obs_shards"] == 4 and "data" in result["obs_spec"]
    # The env physics are per-env and identical; only float reduction order may differ.
    assert result["max_param_diff"] <= 1e-4 * max(result["param_scale"], 1.0), result
    assert abs(result["reward_single"] - result["reward_sharded"]) < 1e-4, result
    assert result["episodes_single"] == result["episodes_sharded"], result
