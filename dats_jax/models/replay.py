"""A fixed-capacity replay buffer of transitions (s, executed a, s') as arrays.

Capacity C is static (the array shapes); the fill level is a traced int32, so inserting and
training jit once for any amount of data. Rows with a non-finite value are dropped on insert and
counted, never written: a NaN in the data would otherwise reach the normaliser and the weights.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class ReplayBuffer(NamedTuple):
  obs: jax.Array        # [C, S]
  action: jax.Array     # [C, A]
  next_obs: jax.Array   # [C, S]
  size: jax.Array       # int32: number of valid rows (<= C)
  cursor: jax.Array     # int32: next row to write (circular)

  @property
  def capacity(self) -> int:
    return self.obs.shape[-2]


def replay_init(capacity: int, obs_size: int, action_size: int,
                next_obs_size: int | None = None) -> ReplayBuffer:
  """An empty buffer of static capacity C (``next_obs`` rows may be wider, e.g. [s', r, d])."""
  if capacity < 1:
    raise ValueError(f"capacity must be positive, got {capacity}")
  z = lambda d: jnp.zeros((capacity, d), jnp.float32)
  return ReplayBuffer(z(obs_size), z(action_size), z(next_obs_size or obs_size),
                      jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


@jax.jit
def replay_add(buffer: ReplayBuffer, obs: jax.Array, action: jax.Array, next_obs: jax.Array,
               mask: jax.Array | None = None):
  """Appends B transitions (circularly, oldest overwritten first).

  Args:
    buffer: the buffer.
    obs, action, next_obs: [B, S], [B, A], [B, S].
    mask: optional [B] bool; False rows are skipped (e.g. steps after termination).

  Returns:
    (new buffer, number of rows dropped for non-finite values).
  """
  b, cap = obs.shape[0], buffer.capacity
  if b > cap:
    raise ValueError(f"cannot add {b} rows to a buffer of capacity {cap}")
  finite = (jnp.all(jnp.isfinite(obs), -1) & jnp.all(jnp.isfinite(action), -1)
            & jnp.all(jnp.isfinite(next_obs), -1))
  keep = finite if mask is None else finite & mask
  dropped = jnp.sum(~finite if mask is None else (~finite & mask)).astype(jnp.int32)
  # Compact kept rows to the front (stable), then write them at cursor, cursor+1, ...
  order = jnp.argsort(~keep, stable=True)
  n_keep = jnp.sum(keep).astype(jnp.int32)
  j = jnp.arange(b)
  rows = jnp.where(j < n_keep, (buffer.cursor + j) % cap, cap)  # cap: out of bounds, dropped
  put = lambda dst, src: dst.at[rows].set(src[order], mode="drop")
  new = ReplayBuffer(put(buffer.obs, obs), put(buffer.action, action),
                     put(buffer.next_obs, next_obs),
                     jnp.minimum(buffer.size + n_keep, cap),
                     (buffer.cursor + n_keep) % cap)
  return new, dropped


def replay_sample(key: jax.Array, buffer: ReplayBuffer, batch_size: int):
  """B transitions drawn uniformly (with replacement) from the valid rows."""
  idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
  return buffer.obs[idx], buffer.action[idx], buffer.next_obs[idx]
