"""Sharding the seeds axis over devices (and processes) with ``jax.sharding``.

Every per-seed array has a leading seeds axis; a 1-D mesh named ``seeds`` splits it. Nothing
else is sharded: seeds are independent, so XLA partitions the vmapped computations without
communication, and metrics are gathered once per trial.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def make_seed_mesh(devices, seeds: int):
  """A 1-D ``Mesh`` named ``seeds`` over the requested devices, or None for no sharding."""
  if devices is None or devices == 1:
    return None
  pool = jax.devices()
  n = len(pool) if devices == "all" else devices
  if isinstance(n, bool) or not isinstance(n, int) or n < 1:
    raise ValueError(f"devices must be a positive integer or 'all', got {devices!r}")
  if n > len(pool):
    raise ValueError(f"devices={n} but only {len(pool)} device(s) are visible")
  if seeds % n:
    raise ValueError(f"seeds ({seeds}) must be a multiple of the number of devices ({n}) "
                     "to shard the seeds axis; change --seeds or --devices")
  return jax.sharding.Mesh(np.array(pool[:n]), ("seeds",))


def shard_seeds(x, mesh):
  """``x`` with its leading seeds axis split over ``mesh`` (works across processes too)."""
  sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("seeds"))
  if jax.process_count() == 1:
    return jax.device_put(x, sharding)
  host = np.asarray(x) if not jnp.issubdtype(x.dtype, jax.dtypes.prng_key) else None
  if host is None:  # typed keys travel as their raw data
    data = shard_seeds(jax.random.key_data(x), mesh)
    return jax.random.wrap_key_data(data)
  return jax.make_array_from_callback(host.shape, sharding, lambda idx: host[idx])


def gather(x) -> np.ndarray:
  """A host NumPy copy of a (possibly sharded, possibly multi-process) array."""
  if jax.process_count() > 1 and isinstance(x, jax.Array) and not x.is_fully_addressable:
    from jax.experimental import multihost_utils
    return np.asarray(multihost_utils.process_allgather(x, tiled=True))
  return np.asarray(x)
