"""The fp8 kernel's operands as XLA writes them (:mod:`dats_jax.models.fp8_rollout`): the
model packed once (:func:`pack`, :class:`Fp8Packed`, and the layout's sizes), the actions
rounded to fp8 and padded, and the candidate layout's row order.

Letters: K members, H horizon steps, R rows, N candidates, Q rows a candidate a member, A
actions, S states, SC padded state columns, H' padded hidden units, C ring chunks, L hidden
layers.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from dats_jax.models.ensemble import layer_names, round_operand
from dats_jax.models.fused_wgmma import _round_up
from dats_jax.models.hashed_noise import STATE_COLUMNS

F8 = jnp.float8_e4m3fn
ACTIONS8 = 32           # padded action columns (fp8 wgmma's K comes in 32s)
K8 = 128                # inputs of a ring chunk: the 128-byte swizzle of fp8
STATES = STATE_COLUMNS  # state columns by default (64; or 32: pack's state_columns)
MAX_HIDDEN = 256        # wgmma's largest N
NARROW = 32             # pack's hidden_multiple for the narrow layout (the 32-byte swizzle)
CONST_ROWS = 7          # exp(-max), exp(min), keep, state mean, 1 / state std, mean bias,
                        # log-variance bias


class Fp8Packed(NamedTuple):
  """A model packed for :func:`fp8_rollout.rollout_sampled`."""
  ring: jax.Array     # [K, C, H', 128] fp8: each hidden layer's H'/128 chunks, then the heads'
                      # (their first 2 SC rows), output-major
  first: jax.Array    # [K, H', SC] fp8: layer 0's state rows, output-major
  action: jax.Array   # [K, H', 32] fp8: layer 0's action rows, output-major
  consts: jax.Array   # [K, 7, SC] float32: CONST_ROWS per state column
  bias: jax.Array     # [K, L + 1, H'] float32: layer 0's and each hidden layer's biases
  action_norm: jax.Array  # [K, 2, A] float32: the actions' mean and 1 / std


def _padded(w: jax.Array, rows: int, cols: int) -> jax.Array:
  """[K, rows, cols] float32: w [K, I, O] at the top left, zeros elsewhere."""
  k, i, o = w.shape
  return jnp.zeros((k, rows, cols), jnp.float32).at[:, :i, :o].set(w)


def drawn_columns(obs_size: int, state_columns: int) -> int:
  """The state columns the kernel draws noise for: S rounded up to 16, at most SC."""
  return min(_round_up(obs_size, 16), state_columns)


def default_state_columns(obs_size: int) -> int:
  """The planner's state columns for S state dimensions: 32 where S <= 32 (the target
  planner, walker2d TSinf P 20, took 2.106 ms a plan against 2.227 at 64, x0.946, faster in
  10/10 rounds, the same actions: H100, benchmarks/results/states32_h100_73d5dc5/), else 64."""
  return STATES // 2 if obs_size <= STATES // 2 else STATES


def default_hidden_multiple(hidden_multiple: int | None, stagger: bool) -> int:
  """pack's hidden_multiple for the planner's option (PlannerConfig.hidden_multiple): NARROW
  (32) unstaggered where None or 32, else K8 (128: 64 asks for it). The narrow layout took
  the target planner (walker2d TSinf P 20, 200 units padded to 224 against 256) 2.068 ms a
  plan against 2.138 (x0.967, faster in 10/10 rounds, the same actions; the kernel alone
  x0.969): H200, benchmarks/results/narrow_h200_c5b989d/. Staggering takes the 128-byte
  swizzle, so K8."""
  return NARROW if hidden_multiple in (None, NARROW) and not stagger else K8


def padded_hidden(hidden_sizes, multiple: int = K8) -> int:
  """H': the widest hidden layer rounded up to a multiple of 128 (or of 32: NARROW)."""
  return _round_up(max(hidden_sizes), multiple)


def chunk_widths(h: int) -> list[int]:
  """The inputs of each ring chunk of a layer with H' inputs: 128 each, the last fewer at a
  narrow H' (96 at 224)."""
  return [min(K8, h - i) for i in range(0, h, K8)]


def layout_bytes(h: int, swizzle: int | None = None) -> int:
  """The swizzle (bytes) of the ring and the activations: 128, or 32 where H' is no multiple
  of 128 (the narrow layout: operand slices at multiples of 32) or where asked."""
  return swizzle or (K8 if h % K8 == 0 else NARROW)


def pack(params, normalizer, obs_size: int, absolute, state_columns: int = STATES,
         hidden_multiple: int = K8) -> Fp8Packed:
  """Packs EnsembleMLP parameters (leading axis K) and the input normaliser for
  :func:`fp8_rollout.rollout_sampled`. ``absolute`` [S] marks the targets predicted outright (the others
  are deltas). ``state_columns``: the kernel's padded state columns, 64 or 32 (S <= 32:
  half the states' shared memory and output, heads of 64 outputs; the planner's choice where
  S <= 32, :func:`default_state_columns`). Raises ValueError when S > state_columns, A > 32
  or a hidden layer is wider than 256. ``hidden_multiple``: hidden layers padded to a multiple
  of 128 or of 32 (NARROW: 224 for 200 units, each product at N = 224 and its last chunk at
  K = 96, the ring and activations in the 32-byte swizzle; the planner's choice unstaggered,
  :func:`default_hidden_multiple`)."""
  names = layer_names(sum(1 for n in params if n.startswith("layer_")))
  kernels = [params[n]["kernel"] for n in names]                  # [K, I, O]
  biases = [params[n]["bias"][:, 0, :] for n in names]            # [K, O]
  k, n_in, _ = kernels[0].shape
  s, a = obs_size, n_in - obs_size
  sc = state_columns
  if sc not in (STATES, STATES // 2):
    raise ValueError(f"the fp8 roll-out takes state_columns {STATES} or {STATES // 2}, got {sc}")
  if s > sc:
    raise ValueError(f"the fp8 roll-out takes at most {sc} state dimensions at state_columns "
                     f"{sc}, got {s}")
  if a > ACTIONS8:
    raise ValueError(f"the fp8 roll-out takes at most {ACTIONS8} action dimensions, got {a}")
  if hidden_multiple not in (K8, NARROW):
    raise ValueError(f"the fp8 roll-out pads hidden layers to a multiple of {K8} or {NARROW}, "
                     f"got {hidden_multiple}")
  widest = max(w.shape[2] for w in kernels[:-1])
  h = max(padded_hidden([widest], hidden_multiple), 2 * sc)     # the heads' rows fit a chunk
  if h > MAX_HIDDEN:
    raise ValueError(f"the fp8 roll-out takes hidden layers of at most {MAX_HIDDEN} units, "
                     f"got {widest}")
  out_t = lambda m: round_operand(jnp.swapaxes(m, -1, -2), F8)  # noqa: E731 - output-major
  w0 = kernels[0]
  first = out_t(_padded(w0[:, :s], sc, h))                                    # [K, H', SC]
  action = out_t(_padded(w0[:, s:], ACTIONS8, h))                              # [K, H', 32]
  chunks = []
  for w in kernels[1:-1]:
    m = _padded(w, _round_up(h, K8), h)                           # [K, H' up to 128s, H']
    chunks += [m[:, i:i + K8] for i in range(0, h, K8)]                        # [K, 128, H']
  w_out = kernels[-1]
  heads = jnp.zeros((k, _round_up(h, K8), 2 * sc), jnp.float32)
  heads = heads.at[:, :w_out.shape[1], :s].set(w_out[:, :, :s])
  heads = heads.at[:, :w_out.shape[1], sc:sc + s].set(w_out[:, :, s:2 * s])
  chunks += [jnp.zeros((k, K8, h), jnp.float32).at[:, :, :2 * sc].set(heads[:, i:i + K8])
             for i in range(0, h, K8)]
  ring = jnp.stack([out_t(c) for c in chunks], axis=1)                         # [K, C, H', 128]
  b_out = biases[-1]
  keep = 1.0 - jnp.broadcast_to(jnp.asarray(absolute, jnp.float32), (k, s))
  mean, std = normalizer.mean, normalizer.std
  rows = ((jnp.exp(-params["max_logvar"][:, 0]), 1.0), (jnp.exp(params["min_logvar"][:, 0]), 1.0),
          (keep, 1.0), (jnp.broadcast_to(mean[:s], (k, s)), 0.0),
          (jnp.broadcast_to(1.0 / std[:s], (k, s)), 1.0), (b_out[:, :s], 0.0),
          (b_out[:, s:2 * s], 0.0))
  consts = jnp.stack([jnp.full((k, sc), fill, jnp.float32).at[:, :s].set(x)
                      for x, fill in rows], axis=1)
  action_norm = jnp.broadcast_to(jnp.stack([mean[s:], 1.0 / std[s:]]), (k, 2, a))
  bias = jnp.stack([jnp.zeros((k, h), jnp.float32).at[:, :b.shape[1]].set(b)
                    for b in biases[:-1]], axis=1)                             # [K, L + 1, H']
  return Fp8Packed(ring, first, action, consts, bias, action_norm)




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
