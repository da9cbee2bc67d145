"""Where a result came from: device, library versions, commit and date.

Benchmark records and run folders (``environment.json``) carry :func:`environment`, so a
figure can be traced to the code and the physics that produced it: the MJX tasks are chaotic,
so anything that moves a trajectory by a rounding error (another MuJoCo or MJX release, say)
makes two runs of one seed part ways after a few trials. So does another host CPU: XLA compiles
for the host's vector instructions (AVX2, AVX-512, ...), which can round differently, so records
name the host CPU too (``host_cpu``).
"""

from __future__ import annotations

import datetime
import os
import platform
import subprocess
from importlib import metadata

import jax

import dats_jax

# The distributions whose versions a record names (None where one is not installed).
PACKAGES = ("jaxlib", "flax", "optax", "chex", "numpy", "mujoco", "mujoco-mjx", "brax")


def _version(pkg: str) -> str | None:
  try:
    return metadata.version(pkg)
  except metadata.PackageNotFoundError:
    return None


def commit() -> str | None:
  """$DATS_COMMIT (set by scripts run where there is no .git), else the checkout's short HEAD."""
  found = os.environ.get("DATS_COMMIT")
  if found:
    return found
  try:
    return subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=False,
        timeout=10, cwd=os.path.dirname(os.path.abspath(__file__))).stdout.strip() or None
  except (OSError, subprocess.SubprocessError):
    return None


# The host vector extensions that change what XLA's CPU backend emits.
CPU_FEATURES = ("avx", "avx2", "fma", "avx512f", "amx_tile", "asimd", "sve")


def host_cpu(cpuinfo: str = "/proc/cpuinfo") -> str:
  """The host CPU's model name and vector extensions, e.g. ``"AMD EPYC [avx avx2 fma]"``
  (``platform.processor()`` where ``cpuinfo`` cannot be read)."""
  try:
    with open(cpuinfo) as f:
      text = f.read(1 << 16)
  except OSError:
    return platform.processor() or platform.machine()
  fields = {}
  for line in text.splitlines():
    key, sep, value = line.partition(":")
    if sep:
      fields.setdefault(key.strip().lower(), value.strip())
  name = fields.get("model name") or fields.get("cpu part") or platform.machine()
  flags = set((fields.get("flags") or fields.get("features") or "").split())
  return f"{name} [{' '.join(f for f in CPU_FEATURES if f in flags)}]"


def environment() -> dict:
  """Device, host CPU, library versions, commit, XLA_FLAGS and date (UTC) as a flat JSON-ready
  dict."""
  dev = jax.devices()[0]
  versions = {pkg.replace("-", "_"): _version(pkg) for pkg in PACKAGES}
  return {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
          "device_count": jax.device_count(), "host_cpu": host_cpu(),
          "python": platform.python_version(), "jax": jax.__version__, **versions,
          "dats_jax": dats_jax.__version__,
          "commit": commit(), "xla_flags": os.environ.get("XLA_FLAGS") or None,
          "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}
