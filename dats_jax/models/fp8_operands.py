"""The fp8 kernel's operands as XLA writes them (:mod:`dats_jax.models.fp8_rollout`): the
actions rounded to fp8 and padded, and the candidate layout's row order.

Letters: K members, H horizon steps, R rows, N candidates, Q rows a candidate a member, A
actions.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from dats_jax.models.ensemble import round_operand
from dats_jax.models.fused_wgmma import _round_up

F8 = jnp.float8_e4m3fn
ACTIONS8 = 32           # padded action columns (fp8 wgmma's K comes in 32s)


def action_operand(actions: jax.Array, mean: jax.Array, inv: jax.Array, rows: int,
                   packing: str = "pad") -> jax.Array:
  """The kernel's action operand [K, H, rows, 32] fp8: actions [K, H, R, A] normalised by
  member k's ``mean`` and ``inv`` [K, A] (1 / std), rounded to fp8 and padded with zeros.
  ``packing``: how XLA writes it, the same bytes either way: "pad" (the rounded actions set
  into zeros, an fp8 element at a time) or "words" (padded in float32, rounded and bitcast
  to four fp8 columns a uint32 word and back: a quarter of the elements written;
  benchmarks/fp8_actions.py times both: 25.6 us an operand either way in its device loop on an
  H200 at c5b989d, bf16's 23.8, so that loop's overhead hid any difference; undecided)."""
  k, h, r, a = actions.shape
  normed = (actions - mean[:, None, None]) * inv[:, None, None]
  if packing == "pad":
    return jnp.zeros((k, h, rows, ACTIONS8), F8).at[:, :, :r, :a].set(round_operand(normed, F8))
  if packing != "words":
    raise ValueError(f"action packing is pad or words, got {packing!r}")
  padded = jnp.pad(normed, ((0, 0), (0, 0), (0, rows - r), (0, ACTIONS8 - a)))
  words = lax.bitcast_convert_type(
      round_operand(padded, F8).reshape(k, h, rows, ACTIONS8 // 4, 4), jnp.uint32)
  return lax.bitcast_convert_type(words, F8).reshape(k, h, rows, ACTIONS8)


def candidate_layout_fits(repeats: int, block_rows: int) -> bool:
  """Whether :func:`fp8_rollout.rollout_sampled`'s candidate layout takes ``repeats`` rows a candidate at
  ``block_rows``: a power of two dividing it, block_rows / repeats a multiple of 8 (the
  actions' tile rows)."""
  return (repeats >= 1 and repeats & (repeats - 1) == 0 and block_rows % repeats == 0
          and (block_rows // repeats) % 8 == 0)


def to_candidate_rows(x: jax.Array, block_rows: int) -> jax.Array:
  """[..., N, Q, D] -> [..., R', D]: the kernel's rows in the candidate layout. Each block of
  ``block_rows`` rows holds block_rows / Q candidates, row j block_rows / Q + c of block b
  being candidate b block_rows / Q + c's j-th; N is padded with zero rows to a whole number of
  blocks (R' = N' Q)."""
  *lead, n, q, d = x.shape
  per = block_rows // q
  padded = _round_up(n, per)
  x = jnp.pad(x, [(0, 0)] * len(lead) + [(0, padded - n), (0, 0), (0, 0)])
  x = jnp.swapaxes(x.reshape(*lead, padded // per, per, q, d), -3, -2)
  return x.reshape(*lead, padded * q, d)


def from_candidate_rows(y: jax.Array, n: int, q: int, block_rows: int) -> jax.Array:
  """The inverse of :func:`to_candidate_rows`: [..., R', D] -> [..., N, Q, D]."""
  *lead, rows, d = y.shape
  per = block_rows // q
  y = jnp.swapaxes(y.reshape(*lead, rows // (q * per), q, per, d), -3, -2)
  return y.reshape(*lead, rows // q, q, d)[..., :n, :, :]
