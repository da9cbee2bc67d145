"""Counter-based normal draws for the whole-horizon kernel's in-kernel noise.

:mod:`dats_jax.models.wgmma_rollout` draws TSinf's noise inside the kernel, each step from
(step, row, column) counters and two seed words a member; these functions give the same draws
in XLA (for references and tests) and make the seed words. Integer, log, reciprocal square
root and cosine operations only, so the same code runs on the kernel's register arrays.

Letters: K members, R rows, S states, H horizon steps.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jax import lax

STATE_COLUMNS = 64    # the kernel's padded state columns: a row's counters step by this


def _lowbias32(x: jax.Array) -> jax.Array:
  """A 32-bit integer hash (uint32 -> uint32, a bijection; C. Wellons' "lowbias32")."""
  x = x ^ (x >> 16)
  x = x * jnp.uint32(0x7FEB352D)
  x = x ^ (x >> 15)
  x = x * jnp.uint32(0x846CA68B)
  return x ^ (x >> 16)


def _polar(counter: jax.Array, w0: jax.Array, w1: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Box-Muller's radius and angle from counters and two seed words (see
  :func:`hashed_normal`)."""
  x = _lowbias32(_lowbias32(counter + w0) ^ w1)
  u1 = ((x >> 16).astype(jnp.int32).astype(jnp.float32) + 0.5) * (1.0 / 65536.0)
  u2 = (x & jnp.uint32(0xFFFF)).astype(jnp.int32).astype(jnp.float32) * (1.0 / 65536.0) - 0.5
  v = -2.0 * jnp.log(u1)
  return v * lax.rsqrt(v), (2.0 * math.pi) * u2


def hashed_normal(counter: jax.Array, w0: jax.Array, w1: jax.Array) -> jax.Array:
  """Standard normal draws (float32) from uint32 counters and two uint32 seed words.

  h = lowbias32(lowbias32(counter + w0) ^ w1); Box-Muller on its halves: a radius from the
  high 16 bits ((u + 1/2) / 2^16, so the tails end at 4.9 sigma) and an angle from the low 16.
  Integer, log, reciprocal square root and cosine operations only, so the kernel computes the
  same values from the same counters (on the GPU through approximate log and cosine).
  """
  radius, angle = _polar(counter, w0, w1)
  return radius * jnp.cos(angle)


def hashed_normal_pair(counter: jax.Array, w0: jax.Array,
                       w1: jax.Array) -> tuple[jax.Array, jax.Array]:
  """Two independent standard normals (float32) a counter: Box-Muller's cosine and sine of
  :func:`hashed_normal`'s radius and angle (the cosine is :func:`hashed_normal`'s draw), so
  that one hash, one log and one reciprocal square root give two draws."""
  radius, angle = _polar(counter, w0, w1)
  return radius * jnp.cos(angle), radius * jnp.sin(angle)


def noise_seeds(key: jax.Array, members: int) -> jax.Array:
  """Seed words [K, 2] uint32 for the whole-horizon kernel's in-kernel draws, from a key."""
  return jax.random.bits(key, (members, 2), jnp.uint32)


def counters(t, rows: int, row, col):
  """The counter of draw (step t, row, column) of a member's ``rows`` rows (int32 arithmetic,
  wrapping, then uint32)."""
  return ((t * rows + row) * STATE_COLUMNS + col).astype(jnp.uint32)


def kernel_noise(seeds: jax.Array, horizon: int, rows: int, s: int,
                 paired: int | None = None) -> jax.Array:
  """The draws [K, H, R, S] that the whole-horizon kernel (``wgmma_rollout.rollout_sampled``)
  makes when given ``seeds`` [K, 2] (from :func:`noise_seeds`) for R rows a member: draw
  (k, t, r, j) is
  hashed_normal(counter(t, r, j), seeds[k, 0], seeds[k, 1]); it depends on neither the rows
  per kernel instance nor the other members or seeds of a batch.

  ``paired``: the fp8 kernel's paired draws over its ``paired`` drawn columns (even, at least
  S): with half = paired / 2, draw j < half is the cosine of :func:`hashed_normal_pair` of
  counter(t, r, j) (the same as unpaired) and draw half + j its sine."""
  t = jnp.arange(horizon, dtype=jnp.int32)[:, None, None]
  row = jnp.arange(rows, dtype=jnp.int32)[None, :, None]
  if paired is None:
    counter = counters(t, rows, row, jnp.arange(s, dtype=jnp.int32)[None, None, :])
    return jax.vmap(lambda w: hashed_normal(counter, w[0], w[1]))(seeds)
  if paired % 2 or paired < s:
    raise ValueError(f"paired draws take an even number of columns, at least S ({s}); got "
                     f"{paired}")
  counter = counters(t, rows, row, jnp.arange(paired // 2, dtype=jnp.int32)[None, None, :])
  both = jax.vmap(lambda w: jnp.concatenate(hashed_normal_pair(counter, w[0], w[1]), -1))
  return both(seeds)[..., :s]
