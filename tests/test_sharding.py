"""Sharding the seeds axis over devices changes nothing but where the work runs.

The check runs in a subprocess because the simulated device count is fixed when XLA starts.
"""

import json
import os
import subprocess
import sys
from pathlib import Path


def test_sharded_run_equals_unsharded():
  """Returns, recorded data and the transfer matrix are bit-identical on the CPU; the model
  parameters agree to float32 rounding (reductions are ordered per shard shape by XLA)."""
  env = dict(os.environ)
  env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") +
                      " --xla_force_host_platform_device_count=4").strip()
  env["JAX_PLATFORMS"] = "cpu"
  script = Path(__file__).with_name("sharded_check.py")
  proc = subprocess.run([sys.executable, str(script)], env=env, capture_output=True,
                        text=True, timeout=600)
  assert proc.returncode == 0, proc.stderr[-3000:]
  out = json.loads(proc.stdout.strip().splitlines()[-1])
  assert out["sharded_devices"] == 4
  assert out["returns_equal"] and out["buffers_equal"], out
  assert out["params_max_rel_diff"] < 1e-5, out
  assert "must be a multiple of the number of devices" in out["indivisible_error"]
  assert out["transfer_equal"], out
