"""TSinf's whole horizon in one Hopper warp-group MMA kernel (Pallas, Mosaic GPU backend).

On an H100 the per-step wgmma kernel (:mod:`dats_jax.models.fused_wgmma`) takes about 22 us a
call, and the planner's other work per model step (input padding, the sampled next state, the
member transposes, about 8 more launches) costs as much again (benchmarks/README.md). Under
TSinf every particle keeps its member for the whole horizon, so one kernel instance can roll
its rows of one member through all H steps without leaving the chip: states stay in registers
(float32), each step streams the member's weights from L2 through the same TMA ring as the
per-step kernel, and only the actions, the noise (unless drawn in the kernel) and the states of
the trajectory cross global memory. A CEM iteration is then one launch.

Shared memory is the constraint (227 KiB at 128 rows per instance): the more of it the weight
ring gets, the more chunks are in flight, and on an H100 the ring is latency-bound (a 32 KiB
chunk took 2.1 us with 2 slots and 1.35 us with 3, at 64 rows). So biases ride in the weights
instead of a separate product: two spare input columns of every layer hold 1.0 (the state's
last two columns, and two spare hidden units whose pre-activation c makes swish(c) = 1), and
the weight rows that meet them hold the bias's bf16 high and low parts. The starting states
(float32), the noise and the per-column constants are loaded from shared memory straight into
registers, and layer 0 multiplies the state from registers, so no state copy sits in shared
memory. With ``activations="registers"`` (experimental) the hidden layers' outputs stay in
registers too, as the next product's A operand, which leaves room for 5 slots at 128 rows
instead of 3; on an H200 it is as accurate but slower (5.7 against 5.2 ms per walker2d
action, same card; benchmarks/README.md), so "smem" is the default. Two more options, on by
default: ``swish="tanh"`` (the same function through one approximate tanh an element, in place
of an exp and a division; the hidden layers are packed at half scale, so an accumulator holds
h / 2 and t + t tanh(t) needs no multiply first: exact, the same states, since 2026-12-24) and
``overlap=True`` (a chunk's MMAs run while the next chunk is
awaited; :func:`fused_wgmma.ring_products`). Together they took the kernel from 0.995 to 0.888
ms for 30 walker2d steps on an H200, states as accurate (2.57e-3 against 2.58e-3 after 30
steps), and the paper's pendulum run from 174 to 157 s with the same returns (last 10 trials
169.3 either way, 10 seeds; benchmarks/README.md); ``swish="exact"``, ``overlap=False`` give
the earlier kernel. For the chunk time (about 1.9 us against 0.56 us of MMAs): ``half_chunks``
streams each chunk as two of half the columns, twice the slots in the same shared memory, and
with ``stagger`` each layer's left half's swish runs during its right half's last MMAs; at
H' = 256 both are the default since 2026-12-21 (4.6% off the walker2d TSinf planner on an H100,
3.5% on an H200, timed in turn with whole chunks; :func:`chunk_options`). Experimental:
``stagger="across"`` (the right half's swish during the next layer's first MMAs) and
``swish="tanh-bf16"`` (swish on packed bf16 pairs); and
``trace_dir`` records each warp group's named regions with Mosaic GPU's profiler
(benchmarks/wgmma_rollout_profile.py sums them).

Operands are bf16 with float32 accumulation. Given seed words instead of draws (the planner's
default since 2026-12-22), each step draws its noise in the kernel (float32, a counter hash and
Box-Muller: :func:`hashed_noise.kernel_noise`), so no noise array crosses global memory: on an H200 that took
the walker2d TSinf planner from 4.02 to 3.50 ms an action (benchmarks/README.md). Given draws,
they are rounded to bf16 (the sampled offset std * noise to about 3 significant digits).
States are padded to 64 columns (at most 62 used), actions to 16, hidden layers to one
multiple of 64 (at most 256, with two units to spare; of 16 with ``hidden_multiple=16``).

Letters: K members, R rows, S states, A actions, H horizon steps, H' padded hidden units,
L hidden-to-hidden layers, C weight chunks of 64 rows per step.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from dats_jax.models.ensemble import layer_names
from dats_jax.models.hashed_noise import STATE_COLUMNS
from dats_jax.models.fused import fold_normalizer
from dats_jax.models.fused_wgmma import (BLOCK_ROWS, CHUNK, HALF, MAX_HIDDEN, ONES, SWISH,
                                         _round_up, _side_by_side, _transforms, _with_bias,
                                         fold_vmap_into_members, ring_products,
                                         store_activations, swish_function)
from dats_jax.models.warp_groups import (hand_over_after, horizon_kernel, mma_turns,
                                         noise_scale, row_constant, spare_trace_regions,
                                         steps, trace_option, warp_group_draws)

ACTIONS = 16          # padded action columns: the K of layer 0's action product
STATES = STATE_COLUMNS  # padded state columns (64); the last two hold 1.0 (the bias inputs)
# the states buffer's layout (_kernel_call's swizzled_states): float32 tiles of 16 columns (64
# bytes, so that a state's sampled columns, a multiple of 16, slice whole tiles), 64-byte swizzle
STATE_TRANSFORMS = (plgpu.TilingTransform((8, 16)), plgpu.SwizzleTransform(64))
MAX_SLOTS = 5         # ring slots at most; at hidden 256, 3 fit beside the activations at 128 rows, 4 at 64
_SHARED_MEMORY_BYTES = 227 * 1024
_BARRIER_BYTES = 512  # room for the mbarriers (8 bytes each) and their alignment
_ALIGN = 1024         # each shared-memory buffer's alignment (the 128-byte swizzle's)


class RolloutPacked(NamedTuple):
  """Weights of K members for :func:`rollout_sampled` (padded sizes primed)."""

  ring: jax.Array           # [K, C, 64, H'] bf16: layer 0's state rows (bias rows 62, 63), each
                            # hidden layer's 64-row chunks (bias rows H'-2, H'-1), then the
                            # log-variance and the mean heads, each as its 64-row pieces side by
                            # side (narrow layout: both heads side by side, chunked as a layer)
  action_kernel: jax.Array  # [K, 16, H'] bf16: layer 0's action rows
  consts: jax.Array         # [K, 3, 64] float32 per-column constants: exp(-max log-variance),
                            # exp(min log-variance) (1 past S), and keep: 1 where next = state
                            # + target (deltas and the ones columns), 0 where the target is the
                            # state


NARROW = 16           # pack_rollout's hidden_multiple for the narrow layout (32-byte swizzle)


def padded_hidden(hidden_sizes, multiple: int = CHUNK) -> int:
  """H': the hidden units the kernel multiplies for these hidden widths (the widest and the
  two ones units, rounded up to a multiple of ``multiple``: 64, or 16 for the narrow layout)."""
  return _round_up(max(hidden_sizes) + ONES, multiple)


def _pieces(h: int) -> list[int]:
  """Rows of each 64-row ring chunk of a layer with H' inputs (the last one shorter at an H'
  that is no multiple of 64)."""
  return [min(CHUNK, h - i) for i in range(0, h, CHUNK)]


def _step_layout(c: int, h: int) -> tuple[int, list[int]]:
  """(L, owner) of a step's C ring chunks at H': owner[j] is 0 for layer 0's state chunk, n for
  hidden layer n's chunks, -2 and -1 for the log-variance and the mean heads, in that order (one
  chunk each, their 64-row pieces side by side; the log-variance first, so that its softplus
  bounds can run while the mean's product does), or, in the narrow layout (H' no multiple of
  64), -3 for the two heads together (64 columns each, side by side) in 64-row chunks like a
  hidden layer's."""
  per = len(_pieces(h))
  heads = 2 if h % CHUNK == 0 else per
  layers = (c - 1 - heads) // per
  tail = [-2, -1] if h % CHUNK == 0 else [-3] * per
  return layers, [0] + [n for n in range(1, layers + 1) for _ in range(per)] + tail


def pack_rollout(params, normalizer, obs_size: int, absolute,
                 hidden_multiple: int = CHUNK) -> RolloutPacked:
  """Packs EnsembleMLP parameters (leading axis K) and the input normaliser.

  ``absolute`` [S] marks the target dimensions predicted outright (the rest are deltas). The
  network's inputs must be the raw [obs, action]. ``hidden_multiple``: H' is the widest hidden
  layer and its two ones units rounded up to a multiple of 64 (the default: operands in the
  128-byte swizzle) or of 16 (:data:`NARROW`, experimental: 208 against 256 for 200 units,
  0.69x the multiply-adds of a walker2d step; operands in the 32-byte swizzle, each layer's last
  ring chunk shorter, the two heads in one product; whole chunks only). Raises ValueError when
  S > 62, A > 16, a hidden layer is wider than 254 units, or the narrow H' is under 128.
  """
  if hidden_multiple not in (CHUNK, NARROW):
    raise ValueError(f"hidden_multiple must be {CHUNK} or {NARROW}, got {hidden_multiple}")
  names = layer_names(sum(1 for n in params if n.startswith("layer_")))
  kernels = [params[n]["kernel"] for n in names]                  # [K, I, O]
  biases = [params[n]["bias"][:, 0, :] for n in names]            # [K, O]
  kernels[0], b0 = fold_normalizer(kernels[0], params[names[0]]["bias"], normalizer)
  biases[0] = b0[:, 0, :]
  k, n_in, _ = kernels[0].shape
  s, a = obs_size, n_in - obs_size
  if s > STATES - ONES:
    raise ValueError(f"kernel 'wgmma-rollout' takes at most {STATES - ONES} state dimensions, "
                     f"got {s}")
  if a > ACTIONS:
    raise ValueError(f"kernel 'wgmma-rollout' takes at most {ACTIONS} action dimensions, got {a}")
  widest = max(w.shape[2] for w in kernels[:-1])
  h = padded_hidden([widest], hidden_multiple)
  if h > MAX_HIDDEN:
    raise ValueError(f"kernel 'wgmma-rollout' takes hidden layers of at most "
                     f"{MAX_HIDDEN - ONES} units, got {widest}; use 'fused-split'")
  if h % CHUNK and h < 2 * CHUNK:
    raise ValueError(f"kernel 'wgmma-rollout' pads hidden layers to a multiple of 16 only from "
                     f"{2 * CHUNK} units (here {h}: the two heads share a chunk's columns); "
                     f"use hidden_multiple={CHUNK}")
  rows = _round_up(h, CHUNK)                # a layer's ring rows (the last chunk's tail zero)
  per = rows // CHUNK
  w0 = kernels[0]
  # Hidden layers at half scale (HALF): the kernel's accumulators hold h / 2, which the swish
  # takes as is; halving is exact for bf16 and float32 alike (bias parts included), so the
  # states are the same as at full scale
  chunks = [HALF * _with_bias(w0[:, :s], biases[0], STATES, h, STATES - ONES, True)[:, None]]
  for w, b in zip(kernels[1:-1], biases[1:-1]):
    chunks.append(HALF * _with_bias(w, b, rows, h, h - ONES, True).reshape(k, per, CHUNK, h))
  w_out, b_out = kernels[-1], biases[-1]
  heads = [_with_bias(w_out[:, :, cols], b_out[:, cols], rows, CHUNK, h - ONES, False)
           for cols in (slice(0, s), slice(s, 2 * s))]         # [K, rows, 64] each
  if h % CHUNK == 0:             # the log-variance head first (see _step_layout)
    chunks += [_side_by_side(m) for m in heads[::-1]]
  else:                           # both heads side by side in the columns, chunked as a layer
    both = jnp.zeros((k, rows, h), jnp.float32).at[:, :, :2 * CHUNK].set(
        jnp.concatenate(heads, axis=-1))
    chunks.append(both.reshape(k, per, CHUNK, h))
  action = HALF * jnp.zeros((k, ACTIONS, h), jnp.float32).at[:, :a, :w0.shape[2]].set(w0[:, s:])
  keep = 1.0 - jnp.broadcast_to(jnp.asarray(absolute, jnp.float32), (k, s))
  consts = jnp.stack([jnp.full((k, STATES), fill, jnp.float32).at[:, :s].set(x)
                      for x, fill in ((jnp.exp(-params["max_logvar"][:, 0]), 1.0),
                                      (jnp.exp(params["min_logvar"][:, 0]), 1.0), (keep, 1.0))],
                     axis=1)
  return RolloutPacked(jnp.concatenate(chunks, axis=1).astype(jnp.bfloat16),
                       action.astype(jnp.bfloat16), consts)


def _shared_bytes(h: int, groups: int, slots: int = 3, activations: str = "smem",
                  halves: int = 1, drawn: bool = False) -> int:
  """Shared memory of one instance: actions, noise (``drawn``: only the two seed words a
  column, the draws made in the kernel), activations (unless they stay in registers), ring
  (slots of H' / halves columns), action kernel (bf16); constants and the states (float32: the
  starting states in, each step's out); each buffer starts on a 1 KiB boundary (the narrow
  layout's odd sizes took 888 bytes more than their sum); the barriers."""
  rows = groups * BLOCK_ROWS
  buffers = [2 * rows * ACTIONS, 4 * 2 * STATES if drawn else 2 * rows * STATES,
             2 * slots * CHUNK * h // halves, 2 * ACTIONS * h, 4 * 3 * STATES, 4 * rows * STATES,
             2 * rows * h if activations == "smem" else 0]
  return sum(_round_up(b, _ALIGN) for b in buffers) + _BARRIER_BYTES


def _half_index(j: int, q: int, c: int, h: int, stagger: bool) -> int:
  """Where half q (0 left, 1 right columns) of chunk j sits in the halved ring of C chunks at
  H' columns: right after the chunk's other half, or with ``stagger`` for a hidden layer's
  chunks all their left halves first, then all their right halves (the order its MMAs run)."""
  per = h // CHUNK                        # chunks of a hidden layer
  if not stagger or not 1 <= j < c - 2:
    return 2 * j + q
  first = 1 + (j - 1) // per * per        # the layer's first chunk
  return 2 * first + q * per + j - first


def halve_ring(ring: jax.Array, stagger: bool | str = False) -> jax.Array:
  """[K, C, 64, H'] -> [K, 2C, 64, H'/2]: each chunk as its left and its right columns (a
  hidden layer's first and last H'/2 outputs; a head's first and last pieces), in the order of
  :func:`_half_index`."""
  k, c, rows, h = ring.shape
  halved = jnp.stack([ring[..., :h // 2], ring[..., h // 2:]], axis=2).reshape(
      k, 2 * c, rows, h // 2)
  if not stagger:
    return halved
  order = [0] * (2 * c)
  for j in range(c):
    for q in range(2):
      order[_half_index(j, q, c, h, True)] = 2 * j + q
  return halved[:, jnp.asarray(order)]


def chunk_options(h: int, activations: str = "smem", overlap: bool = True,
                  half_chunks: bool | None = None,
                  stagger: bool | str | None = None) -> tuple[bool, bool | str]:
  """(half_chunks, stagger) as :func:`rollout_sampled` runs them at H' padded hidden units.

  Left both None, staggered half chunks where they apply (activations in shared memory,
  overlapping MMAs, H' = 256), else whole chunks: in turn with whole chunks in one process
  (benchmarks/ab_planner.py, walker2d TSinf planner) they took 0.954x the time on an H100 and
  0.965x on an H200, faster in each of 10 rounds on both, with the same actions
  (benchmarks/README.md). ``stagger`` given alone brings half chunks; ``half_chunks`` given
  alone, no stagger.
  """
  if half_chunks is None and stagger is None:
    on = activations == "smem" and bool(overlap) and h == 4 * CHUNK
    return on, on
  if half_chunks is None:
    return bool(stagger), stagger
  return bool(half_chunks), (False if stagger is None else stagger)


def _slots(h: int, groups: int, c: int, activations: str = "smem", halves: int = 1,
           drawn: bool = False) -> int:
  """Ring slots by default: the most (at most MAX_SLOTS and C, times ``halves``) that fit
  shared memory and divide the ring chunks of a step, C times ``halves``, else the most that
  fit, at least 2.

  A count that divides C keeps each chunk's slot the same from step to step, so the kernel's
  loop body holds one step; otherwise it holds slots / gcd(C, slots) steps. On an H100 at
  walker2d sizes (C = 15, 64 rows, 80 instances) 3 slots took 1.35 us a chunk, 2 slots 2.09
  and 4 slots (four steps a loop body) 2.36 (benchmarks/README.md).
  """
  fits = [n for n in range(2, halves * min(MAX_SLOTS, c) + 1)
          if _shared_bytes(h, groups, n, activations, halves, drawn)
          <= _SHARED_MEMORY_BYTES] or [2]
  return max(fits, key=lambda n: (halves * c % n == 0, n))


def _kernel_call(ring, action_kernel, consts, x0, actions, noise, *,
                 groups: int, slots: int, activations: str, swish: str, overlap: bool,
                 state_in: str, piecewise: bool, interpret: bool,
                 trace: tuple[str, int] | None = None, halves: int = 1,
                 stagger: bool | str = False, sampled: int = STATES, drawn: int = 0,
                 early_draws: bool = False, swizzled_states: bool = True,
                 pingpong: bool = False):
  """The pallas kernel: member k's rows through H steps -> states [K, H, R', 64] float32.

  ``pingpong`` (two compute warp groups, not with stagger "across"): the warp groups take
  turns to issue their products' MMAs (:func:`mma_turns`), layer 0, each hidden layer and each
  head a product.

  ``noise``: the draws [K, H, R', 64] bf16, or with ``drawn`` = R (a member's rows) the seed
  words [K, 2, 64] uint32 (each word on every column), from which each step draws its noise in
  the kernel (:func:`hashed_noise.kernel_noise`), so that no draws are made or read from global memory.
  With ``early_draws`` as well, work that needs no head output is done while a head's
  product runs (ring_products' tail: after its MMAs are issued, before they are awaited)
  instead of after both: at H' a multiple of 64 a step's draws during the log-variance head's
  product and that head's softplus bounds during the mean head's; in the narrow layout the
  draws during the one product of both heads. The same numbers.

  ``swizzled_states``: the float32 states buffer (the start states in, each step's out) sits in
  shared memory in 16-column tiles with the 64-byte swizzle, which the TMA copies undo, rather
  than row-major: a warp group's WGMMA-layout loads and stores of a [64, 64] float32 state
  then spread over the banks (row-major, the rows 256 bytes apart that a warp touches fall in
  the same banks, 8 of them on each).

  ``sampled``: the state columns (a multiple of 16, at most 64) whose log-variance is bounded
  and noise added; the rest, which hold no state (padding and the two ones), keep the mean's
  value, so their exp and log are not computed.

  Warp-specialised like :mod:`fused_wgmma`: ``groups`` compute warp groups take 64 rows each
  and carry their states in registers; one more issues the TMA copies: per step the actions,
  the C weight chunks through the ring (``slots`` of them, 2 <= slots <= C) and the noise.
  With ``activations="registers"`` each layer's bf16 output stays in registers as the next
  layer's wgmma A operand instead of a shared-memory buffer (the interpreter, which multiplies
  shared-memory operands only, still gets the buffer). With ``state_in="smem"`` a step reads
  its state from the shared-memory buffer the last step's states left from (the start states
  at step 0) instead of carrying it in registers through the MLP; with ``piecewise`` each
  layer's activations are computed and stored 64 columns at a time. Both lower the compute
  warp groups' peak register count (the accumulator alone is 128 registers a thread at H' 256).
  With ``trace`` = (directory, events) each warp group records the clock at the entry and exit
  of the named regions (``jax.named_scope``: chunk_wait, mma_wait, swish, slot_wait, ...), at
  most ``events`` of them, and each call writes them to the directory as a Chrome trace
  (Mosaic GPU's profiler; the buffer takes the spare shared memory). With ``halves`` = 2 the
  ring holds each chunk as two of half the columns ([K, 2C, 64, H'/2], :func:`halve_ring`): twice
  the slots in the same shared memory, each layer's product in two accumulators of H'/2
  columns; with ``stagger`` as well, each layer multiplies its left half's chunks first, and
  the left half's swish runs while the right half's last two chunks are multiplied (those read
  only the right half of the layer's input, so the left half of the buffer is free); with
  ``stagger="across"`` the right half's swish then runs while the next layer's first two
  chunks (which read only the left half) are multiplied, and a layer's right accumulator is
  allocated only once the layer before's right half is stored (``across_layers`` below).
  """
  k, cs, _, w = ring.shape          # cs ring chunks of w columns
  h, c = w * halves, cs // halves   # H' and C: the chunks of 64 rows by H' columns
  layers, owner = _step_layout(c, h)
  _, horizon, r, _ = actions.shape
  block = groups * BLOCK_ROWS
  pieces = _pieces(h)             # rows of a layer's chunks (the last one short if narrow)
  narrow_h = h % CHUNK != 0       # the narrow layout: 32-byte swizzle, the heads in one product
  # rows of each ring chunk of a step: layer 0's state chunk and the aligned heads' 64; a layer's
  # chunk i (heads too, if narrow) pieces[i]
  chunk_rows = [CHUNK if o in (0, -1, -2) else pieces[owner[:j].count(o)]
                for j, o in enumerate(owner)]
  bf, f32 = jnp.bfloat16, jnp.float32
  cols = lambda j: pl.ds(j * CHUNK, pieces[j])  # noqa: E731
  swizzled = _transforms(NARROW if narrow_h else CHUNK)   # the ring's and activations' tiles
  wgmma_layout = plgpu.Layout.WGMMA
  keep_h = activations == "smem" or interpret
  swish_fn = swish_function(swish, interpret)   # of h / 2: the ring's layers at HALF scale
  across = stagger == "across"

  def load(ref, idx, layout):
    """ref[idx] into registers with ``layout``; the interpreter knows only plain reads."""
    if interpret:
      return ref.at[idx][...]
    return plgpu.load(ref, (idx,), layout=layout, optimized=False)

  def body(ring_g, ak_g, consts_g, x0_g, act_g, noise_g, out_g):
    member, row_block = lax.axis_index("k"), lax.axis_index("r")
    wg = lax.axis_index("wg")
    rows = pl.ds(row_block * block, block)

    def scoped(a_s, n_s, ring_s, ak_s, consts_s, out_s,
               loaded, ready, consumed, a_ready, a_free, n_ready, n_free, turn, *scratch):
      h_s = scratch[0] if keep_h else None
      x_s = scratch[1:] if interpret else ()

      def slot(phase, j):           # ring slot of ring chunk j of a step: static, given the phase
        return (phase * cs + j) % slots

      @pl.when(wg == groups)
      def _memory():
        if groups > 1:
          plgpu.set_max_registers(40, action="decrease")
        for src, dst in ((x0_g.at[member, rows], out_s), (ak_g.at[member], ak_s),
                         (consts_g.at[member], consts_s),
                         *([(noise_g.at[member], n_s)] if drawn else [])):
          plgpu.copy_gmem_to_smem(src, dst, loaded.at[0])

        def step(t, phase, carry):
          @pl.when(t > 0)           # the last actions went into layer 0 of step t - 1
          def _():
            with jax.named_scope("actions_free_wait"):
              plgpu.barrier_wait(a_free.at[0])
          plgpu.copy_gmem_to_smem(act_g.at[member, t, rows], a_s, a_ready.at[0])
          for j in range(cs):
            s = slot(phase, j)
            if j < slots:
              @pl.when(t > 0)       # step t - 1's last chunks are done with the slot
              def _():
                with jax.named_scope("slot_wait"):
                  plgpu.barrier_wait(consumed.at[s])
            else:
              with jax.named_scope("slot_wait"):
                plgpu.barrier_wait(consumed.at[s])
            if halves == 1 and chunk_rows[j] < CHUNK:    # only the rows it holds
              plgpu.copy_gmem_to_smem(ring_g.at[member, j].at[pl.ds(0, chunk_rows[j])],
                                      ring_s.at[s].at[pl.ds(0, chunk_rows[j])], ready.at[s])
            else:
              plgpu.copy_gmem_to_smem(ring_g.at[member, j], ring_s.at[s], ready.at[s])
            if j == 1 and not drawn:   # step t - 1's noise is used
              @pl.when(t > 0)
              def _():
                with jax.named_scope("noise_free_wait"):
                  plgpu.barrier_wait(n_free.at[0])
              plgpu.copy_gmem_to_smem(noise_g.at[member, t, rows], n_s, n_ready.at[0])
          return carry

        steps(step, horizon, cs, slots)
        for f in range(horizon * cs, horizon * cs + slots):   # every phase observed
          plgpu.barrier_wait(consumed.at[f % slots])
        if not drawn:
          plgpu.barrier_wait(n_free.at[0])
        plgpu.barrier_wait(a_free.at[0])

      @pl.when(wg < groups)
      def _compute():
        if groups > 1:
          plgpu.set_max_registers(232, action="increase")
        mine = pl.ds(wg * BLOCK_ROWS, BLOCK_ROWS)
        plgpu.barrier_wait(loaded.at[0])
        my_turn, pass_turn, last_turn = mma_turns(turn, wg, pingpong and groups == 2
                                                  and not across)

        def handing(items):
          """ring_products' after: the turn passes once the product's first ``slots`` chunks
          (all of them, if fewer) are issued (:func:`hand_over_after`). Handing over after
          the last of a hidden layer's 8 half chunks, with 6 slots, as at 1c4d80c, stalls:
          a call timing it on an H100 ran out its 220 s without a row."""
          return {"after": {hand_over_after(len(items), slots): pass_turn}}

        def chunks(phase, items, acc, tail=None, **options):
          """The (j, pieces) chunks of one product of step phase ``phase`` into acc
          (``options``: ring_products' after, pending and drain)."""
          return ring_products(acc, [(slot(phase, j), pieces) for j, pieces in items], ring_s,
                               ready, consumed, overlap, tail, **options)

        def short(wr, i):           # the rows of a ring slot that a layer's piece i multiplies
          return wr if pieces[i] == CHUNK else wr.at[pl.ds(0, pieces[i])]

        def ring_index(j, q):       # ring chunk of half q of chunk j (j with whole chunks)
          return j if halves == 1 else _half_index(j, q, c, h, stagger)

        def left_swish(acc, running):
          """With ``stagger``: a tail that stores swish(acc), the left half of a layer, while at
          most ``running`` MMA groups still run (none of them on acc or on the left half of
          the activations)."""
          def tail():
            with jax.named_scope("swish"):
              out = plgpu.wgmma_accumulator_load(acc, wait_n=running)
              store_activations(h_s.at[mine].at[:, pl.ds(0, w)], out, swish, piecewise,
                                interpret)
              plgpu.commit_smem()
          return tail if stagger else None

        def column(n, width=STATES):
          """Constant n (0 exp(-max), 1 exp(min log-variance), 2 keep) on every row [64,
          width]."""
          return row_constant(load, consts_s, n, wgmma_layout, width)

        def draws(t):
          """Step t's noise [64, sampled] of this warp group's rows (hashed_noise.kernel_noise)."""
          return warp_group_draws(t, drawn, row_block * block + wg * BLOCK_ROWS, n_s, load,
                                  wgmma_layout, sampled, interpret)

        carried = state_in == "registers"
        start = load(out_s, mine, wgmma_layout) if carried else None   # float32 start states

        def step(t, phase, state):
          with jax.named_scope("actions_wait"):
            plgpu.barrier_wait(a_ready.at[0])
          # Not carried (state None): the last step's states (step 0: the start states), read
          # here and again at the end, so that they are not live through the MLP.
          x = (state if carried else load(out_s, mine, wgmma_layout)).astype(bf)
          if x_s:                   # the interpreter multiplies shared-memory operands only
            x_s[0].at[mine][...] = x
            plgpu.commit_smem()
            x = x_s[0].at[mine]

          def first(*accs):         # one accumulator per ring chunk of a 64-row chunk
            my_turn(t)
            for q, acc in enumerate(accs):
              plgpu.wgmma(acc, a_s.at[mine],
                          ak_s if halves == 1 else ak_s.at[:, pl.ds(q * w, w)])
            items = [(q, lambda wr, acc=acc: [(acc, x, wr)]) for q, acc in enumerate(accs)]
            held = chunks(phase, items, None, left_swish(accs[0], 1), drain=not across,
                          **({} if across else handing(items)))
            plgpu.barrier_arrive(a_free.at[0])   # the action products have finished
            if across:
              return across_layers(1, accs[1], held)
            return [acc[...] for acc in accs[stagger:]]

          def right_swish(acc, running):
            """Stores swish(acc), the right half of a layer, once at most ``running`` MMA
            groups still run (none on acc or on the right half of the activations)."""
            with jax.named_scope("swish"):
              out = plgpu.wgmma_accumulator_load(acc, wait_n=running)
              store_activations(h_s.at[mine].at[:, pl.ds(w, w)], out, swish, piecewise,
                                interpret)
              plgpu.commit_smem()

          def across_layers(n, last_right, held):
            """With stagger "across", hidden layers n..L: each multiplies its left half's first
            two chunks (columns 0-127 of its input) while the layer before's right half's
            swish runs, then its left half's other chunks, then its right half's (whose
            accumulator is allocated only then) with its left half's swish during the last
            two, as plain stagger does. ``last_right``: the layer before's right accumulator,
            its MMAs possibly still running in ``held`` slots. Returns None; the last layer's
            right half is stored before it returns."""
            layer = [j for j in range(c) if owner[j] == n]
            def left(acc):
              items = [(ring_index(j, 0), lambda wr, i=i: [(acc, h_s.at[mine].at[:, cols(i)],
                                                            wr)])
                       for i, j in enumerate(layer)]
              kept = chunks(phase, items, None, after={1: lambda: right_swish(last_right, 2)},
                            pending=held, drain=False)
              def right(racc):
                items = [(ring_index(j, 1), lambda wr, i=i: [(racc, h_s.at[mine].at[:, cols(i)],
                                                              wr)])
                         for i, j in enumerate(layer)]
                if n < layers:
                  kept2 = chunks(phase, items, None, left_swish(acc, 2), pending=kept,
                                 drain=False)
                  return across_layers(n + 1, racc, kept2)
                chunks(phase, items, None, left_swish(acc, 2), pending=kept)
                right_swish(racc, 0)
              return pl.run_scoped(right, plgpu.ACC((BLOCK_ROWS, w), f32))
            return pl.run_scoped(left, plgpu.ACC((BLOCK_ROWS, w), f32))

          def activate(outs):
            """swish(outs) in bf16 (outs: the layer's column blocks, with ``stagger`` the right
            half's only) -> piece(i): its columns 64i..64i+63 as a wgmma A operand."""
            if h_s is None:
              act = swish_fn(outs[0]).astype(bf)
              return lambda i: act[:, i * CHUNK:(i + 1) * CHUNK]
            with jax.named_scope("swish"):
              for q, out in enumerate(outs, start=stagger):
                store_activations(h_s.at[mine] if halves == 1 else
                                  h_s.at[mine].at[:, pl.ds(q * w, w)], out, swish, piecewise,
                                  interpret)
              plgpu.commit_smem()
            return lambda i: h_s.at[mine].at[:, cols(i)]

          accs = [plgpu.ACC((BLOCK_ROWS, w), f32)] * halves
          if across:
            pl.run_scoped(first, *accs)
            piece = lambda i: h_s.at[mine].at[:, cols(i)]  # noqa: E731
          else:
            piece = activate(pl.run_scoped(first, *accs))
          for n in range(1 if not across else layers + 1, layers + 1):
            def hidden(*accs, n=n, piece=piece):
              items = [(ring_index(j, q), lambda wr, i=i, acc=acc: [(acc, piece(i),
                                                                     short(wr, i))])
                       for i, j in enumerate(j for j in range(c) if owner[j] == n)
                       for q, acc in enumerate(accs)]
              # the order of the ring: with stagger the left half's chunks first
              my_turn()
              chunks(phase, sorted(items, key=lambda item: item[0]), None,
                     left_swish(accs[0], 2), **handing(items))
              return [acc[...] for acc in accs[stagger:]]
            piece = activate(pl.run_scoped(hidden, *accs))

          early = drawn and early_draws   # draws (and the noise scale) while the heads' MMAs run
          narrow = lambda v: v if sampled == STATES else v[:, :sampled]  # noqa: E731

          def scale_of(raw):
            """exp(logvar / 2) [64, sampled] from the head's raw output (:func:`noise_scale`)."""
            with jax.named_scope("logvar"):
              return noise_scale(narrow(raw), column(0, sampled), column(1, sampled))

          def draw():
            with jax.named_scope("draws"):
              return draws(t)

          def product(items, width, work):
            """The chunks ``items`` into a fresh [64, width] accumulator -> (its value, work()'s
            value or None); work, if any, runs as the product's tail, while its MMAs do (values
            leave a run_scoped body only as what it returns)."""
            def run(acc):
              got = []
              my_turn()
              chunks(phase, items, acc, (lambda: got.append(work())) if work else None,
                     **handing(items))
              return acc[...], (got[0] if got else None)
            return pl.run_scoped(run, plgpu.ACC((BLOCK_ROWS, width), f32))

          def heads(work=None):   # narrow layout: both heads in one product, 64 columns each
            both, got = product([(j, lambda wr, i=i: [(piece(i),
                                                       short(wr, i).at[:, pl.ds(0, 2 * CHUNK)])])
                                 for i, j in enumerate(j for j in range(c) if owner[j] == -3)],
                                2 * CHUNK, work)
            return both[:, :CHUNK], both[:, CHUNK:], got

          def head(j, work=None):
            per = h // CHUNK // halves    # 64-row pieces of the head in each ring chunk
            return product([(ring_index(j, q), lambda wr, q=q: [(piece(q * per + m),
                                                                wr.at[:, cols(m)])
                                                               for m in range(per)])
                            for q in range(halves)], STATES, work)
          scale = None
          if narrow_h:            # with early, the draws while both heads' product runs
            mean, raw, eps = heads(draw if early else None)
          elif early:             # the log-variance head first, with the draws as it runs,
            raw, eps = head(c - 2, draw)
            mean, scale = head(c - 1, lambda: scale_of(raw))   # then the mean's, its scale
          else:
            (raw, eps), (mean, _) = head(c - 2), head(c - 1)
          if scale is None:
            scale = scale_of(raw)
          if eps is None and drawn:
            eps = draw()
          elif eps is None:
            with jax.named_scope("noise_wait"):
              plgpu.barrier_wait(n_ready.at[0])
          with jax.named_scope("sample"):
            if not drawn:
              eps = narrow(load(n_s, mine, wgmma_layout).astype(f32))
              plgpu.barrier_arrive(n_free.at[0])
            if state is None:
              state = load(out_s, mine, wgmma_layout)
            # Columns from ``sampled`` on hold no state (padding and the two ones): the mean
            # head's are 0 there and keep 1, so they keep their start values in out_s, and
            # only the sampled ones are computed and stored.
            noisy = (narrow(state) * column(2, sampled) + narrow(mean)
                     + scale * eps)
          with jax.named_scope("states_out_wait"):
            plgpu.wait_smem_to_gmem(0)          # step t - 1's states have left out_s
          with jax.named_scope("states_out"):
            if sampled == STATES:
              out_s.at[mine][...] = nxt = noisy
            else:
              out_s.at[mine].at[:, pl.ds(0, sampled)][...] = noisy
              if carried:
                nxt = load(out_s, mine, wgmma_layout)
            plgpu.commit_smem()
          plgpu.copy_smem_to_gmem(out_s.at[mine], out_g.at[
              member, t, pl.ds(row_block * block + wg * BLOCK_ROWS, BLOCK_ROWS)])
          return nxt if carried else None

        steps(step, horizon, cs, slots, start)
        last_turn()
        plgpu.wait_smem_to_gmem(0)

    pl.run_scoped(
        scoped,
        plgpu.SMEM((block, ACTIONS), bf, transforms=_transforms(ACTIONS)),
        (plgpu.SMEM((2, STATES), jnp.uint32) if drawn else
         plgpu.SMEM((block, STATES), bf, transforms=_transforms(STATES))),
        plgpu.SMEM((slots, CHUNK, w), bf, transforms=swizzled),
        plgpu.SMEM((ACTIONS, h), bf, transforms=_transforms(ACTIONS)),
        plgpu.SMEM((3, STATES), f32),
        plgpu.SMEM((block, STATES), f32, transforms=STATE_TRANSFORMS if swizzled_states else ()),
        plgpu.Barrier(num_arrivals=3 + bool(drawn), num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=slots),
        plgpu.Barrier(num_arrivals=groups, num_barriers=slots),
        plgpu.Barrier(num_arrivals=1, num_barriers=1),
        plgpu.Barrier(num_arrivals=groups, num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=1),
        plgpu.Barrier(num_arrivals=groups, num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=2),
        *([plgpu.SMEM((block, h), bf, transforms=swizzled)] if keep_h else []),
        *([plgpu.SMEM((block, STATES), bf, transforms=_transforms(STATES))] if interpret else []),
        collective_axes="wg",
    )

  return horizon_kernel(body, k, horizon, r, block, groups, trace, interpret)(
      ring, action_kernel, consts, x0, actions, noise)


@functools.lru_cache(maxsize=None)
def _batchable(groups: int, slots: int, activations: str, swish: str, overlap: bool,
               state_in: str, piecewise: bool, interpret: bool, trace=None, halves: int = 1,
               stagger: bool | str = False, sampled: int = STATES, drawn: int = 0,
               early_draws: bool = False, swizzled_states: bool = True,
               pingpong: bool = False):
  """The kernel with vmapped axes (seeds) folded into the member axis."""
  return fold_vmap_into_members(
      lambda *args: _kernel_call(*args, groups=groups, slots=slots, activations=activations,
                                 swish=swish, overlap=overlap, state_in=state_in,
                                 piecewise=piecewise, interpret=interpret, trace=trace,
                                 halves=halves, stagger=stagger, sampled=sampled,
                                 drawn=drawn, early_draws=early_draws,
                                 swizzled_states=swizzled_states, pingpong=pingpong))


def trace_events(h: int, groups: int, slots: int, activations: str = "smem",
                 halves: int = 1, drawn: bool = False) -> int:
  """How many regions each warp group can record in the shared memory the kernel leaves spare
  (:func:`spare_trace_regions`)."""
  return spare_trace_regions(_shared_bytes(h, groups, slots, activations, halves, drawn), groups)


@functools.partial(jax.jit, static_argnames=("block_rows", "slots", "activations", "swish",
                                             "overlap", "state_in", "piecewise", "interpret",
                                             "trace_dir", "half_chunks", "stagger", "halved",
                                             "early_draws", "swizzled_states", "pingpong"))
def rollout_sampled(packed: RolloutPacked, x0: jax.Array, actions: jax.Array, noise: jax.Array,
                    block_rows: int = 128, slots: int | None = None,
                    activations: str = "smem", swish: str = "tanh", overlap: bool = True,
                    state_in: str = "registers", piecewise: bool = False,
                    interpret: bool | None = None, trace_dir: str | None = None,
                    half_chunks: bool | None = None,
                    stagger: bool | str | None = None, halved: bool = False,
                    early_draws: bool = False, swizzled_states: bool = True,
                    pingpong: bool = False) -> jax.Array:
  """States [K, H, R, S]: member k's R rows rolled through H actions, sampling its Gaussian.

  Step t: next = from_targets(s, mean_k + exp(logvar_k / 2) * noise[k, t]) as TSinf does step
  by step; one kernel launch for the horizon. Given draws, the noise is rounded to bf16 and
  read from global memory each step; given seed words, each step draws its own in the kernel
  (float32, :func:`hashed_noise.kernel_noise`), and no draws are made or stored outside it.

  Args:
    packed: from :func:`pack_rollout`.
    x0: [K, R, S] start states of each member's rows.
    actions: [K, H, R, A].
    noise: [K, H, R, S] standard normal draws, or seed words [K, 2] uint32
      (:func:`hashed_noise.noise_seeds`) for the kernel's own draws
      (:func:`hashed_noise.kernel_noise` gives them).
    block_rows: rows per kernel instance, 64 or 128 (one or two compute warp groups).
    slots: weight-ring slots, 2 to min(4, C); default: the most that fit shared memory and
      divide C, else the most that fit (walker2d sizes: 3 at 64 and at 128 rows; with
      activations in registers 5 at both).
    activations: "smem" (a shared-memory buffer between layers) or "registers" (each layer's
      output is the next one's wgmma A operand in registers: more room for the ring, more
      register pressure; experimental, slower on an H200).
    swish: how the hidden activations compute swish: "tanh" (h/2 + h/2 tanh(h/2), one
      approximate tanh an element on the GPU; the default), "exact" (h / (1 + exp(-h))) or
      "tanh-bf16" (the same on packed bf16 pairs, rounded to bf16 inside; experimental;
      emulated in XLA ops by the interpreter).
    overlap: issue each weight chunk's MMAs before the previous chunk's have finished (its
      ring slot is then released one chunk later; the default) or wait for them.
    state_in: where a step's state waits while the MLP runs: "registers" (carried) or "smem"
      (read again from the buffer the last step's states leave from; experimental).
    piecewise: compute and store each layer's activations 64 columns at a time instead of all at
      once (activations="smem" only; experimental).
    interpret: run in the Mosaic GPU interpreter; default: when the backend is not a GPU.
    trace_dir: on the GPU, each call writes its warp groups' named regions (chunk_wait,
      mma_wait, swish, slot_wait, ...; clock cycles at entry and exit) to a Chrome trace in this
      directory; the spare shared memory holds :func:`trace_events` regions a warp group, and
      a horizon that may need more is refused (ValueError). For finding where the kernel's
      time goes; slower.
    half_chunks: stream each 64-row weight chunk as two of half the columns (16 KiB at H' 256),
      so that twice the slots fit the same shared memory (6 at walker2d sizes, 128 rows) and
      more of the ring is in flight while a chunk is multiplied; activations="smem" and H' of
      at least 128 only (the weights are re-laid out on every call, a copy of the ring; the
      planner passes PlannerConfig.half_chunks, ``--planner-chunks halves``). With both
      ``half_chunks`` and ``stagger`` None (the default), :func:`chunk_options` picks:
      staggered half chunks at H' = 256 with smem activations and overlapping MMAs (walker2d's
      200 units), whole chunks otherwise.
    stagger: with ``half_chunks`` and ``overlap``, at H' = 256: each layer multiplies its left
      128 output columns' chunks first, then its right ones, and computes the left half's
      swish while the right half's last two chunks (which read only the right half of the
      layer's input) are multiplied, so a layer's swish overlaps its MMAs by half
      (``--planner-chunks staggered``; the default where it applies, see half_chunks).
      ``stagger="across"`` also overlaps the other half: a layer's right half's swish runs
      while the next layer's first two chunks (which read only the left half of their input)
      are multiplied (experimental; as fast as plain stagger when timed in turn on an H100;
      ``--planner-chunks pipelined``).
    halved: ``packed.ring`` is already in the half-chunk layout these options stream
      (:func:`halve_ring` with the same ``stagger``, e.g. once per model update as the
      propagator's ``prepare`` does), so it is not re-laid out on this call; a ring halved
      for options that stream whole chunks is refused (ValueError).
    early_draws: with seed words, each step's draws (and at H' a multiple of 64 the
      log-variance's bounds) are computed while the heads' products run, not after them (the
      same numbers; experimental; ``draws="kernel-early"`` in the planner). Ignored given
      draws.
    pingpong: at 128 rows, the two compute warp groups take turns to issue their products'
      MMAs (:func:`mma_turns`; experimental; ignored with stagger "across"). In the fp8
      kernel, unstaggered, it took the planner to x0.968 of the staggered time on an H100.
    swizzled_states: the states' shared-memory buffer in swizzled 16-column tiles (the
      default since 2026-12-24; the same numbers) or row-major (False, the layout before).
  """
  if stagger not in (None, False, True, "across"):
    raise ValueError(f"kernel 'wgmma-rollout' takes stagger False, True or 'across', "
                     f"got {stagger!r}")
  if block_rows not in (BLOCK_ROWS, 2 * BLOCK_ROWS):
    raise ValueError(f"kernel 'wgmma-rollout' takes block_rows 64 or 128, got {block_rows}")
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  c, h = packed.ring.shape[1], packed.ring.shape[-1]
  if halved:
    c, h = c // 2, 2 * h
  groups = block_rows // BLOCK_ROWS
  if activations not in ("smem", "registers"):
    raise ValueError(f"kernel 'wgmma-rollout' keeps activations in 'smem' or 'registers', "
                     f"got {activations!r}")
  half_chunks, stagger = chunk_options(h, activations, overlap, half_chunks, stagger)
  if halved and not half_chunks:
    raise ValueError("kernel 'wgmma-rollout' got a halved ring (halved=True) for options that "
                     "stream whole chunks")
  halves = 2 if half_chunks else 1
  if h % CHUNK and (half_chunks or activations != "smem"):
    raise ValueError(f"kernel 'wgmma-rollout' streams whole chunks with activations='smem' at "
                     f"hidden layers padded to no multiple of {CHUNK} (here {h})")
  if half_chunks and (activations != "smem" or h < 2 * CHUNK):
    raise ValueError(f"kernel 'wgmma-rollout' streams half chunks with activations='smem' "
                     f"and hidden layers padded to at least {2 * CHUNK} (here {h})")
  if stagger and not (half_chunks and overlap and h == 4 * CHUNK):
    raise ValueError(f"kernel 'wgmma-rollout' staggers a layer's swish with half_chunks, "
                     f"overlap and hidden layers padded to {4 * CHUNK} (here {h})")
  drawn = noise.ndim == 2
  if drawn and (noise.shape[-1] != 2 or noise.dtype != jnp.uint32):
    raise ValueError(f"kernel 'wgmma-rollout' draws its noise from seed words [K, 2] uint32 "
                     f"(hashed_noise.noise_seeds) or takes draws [K, H, R, S]; got {noise.dtype}"
                     f"{list(noise.shape)}")
  slots = _slots(h, groups, c, activations, halves, drawn) if slots is None else slots
  most = halves * min(MAX_SLOTS, c)
  if not 2 <= slots <= most:
    raise ValueError(f"kernel 'wgmma-rollout' takes 2 to {most} ring slots here, got {slots}")
  need = _shared_bytes(h, groups, slots, activations, halves, drawn)
  if need > _SHARED_MEMORY_BYTES:
    raise ValueError(f"kernel 'wgmma-rollout' needs {need // 1024} KiB of shared memory at "
                     f"{block_rows} rows and {slots} ring slots (at most "
                     f"{_SHARED_MEMORY_BYTES // 1024}); use block_rows=64")
  k, horizon, r, a = actions.shape
  s = x0.shape[-1]
  rp = _round_up(r, block_rows)
  x = jnp.zeros((k, rp, STATES), jnp.float32).at[:, :r, :s].set(x0).at[:, :, -ONES:].set(1.0)
  acts = jnp.zeros((k, horizon, rp, ACTIONS), jnp.bfloat16).at[:, :, :r, :a].set(
      actions.astype(jnp.bfloat16))
  if drawn:                                  # each seed word on every column
    eps = jnp.broadcast_to(noise[:, :, None], (k, 2, STATES))
  else:
    eps = jnp.zeros((k, horizon, rp, STATES), jnp.bfloat16).at[:, :, :r, :s].set(
        noise.astype(jnp.bfloat16))
  if swish not in SWISH:
    raise ValueError(f"kernel 'wgmma-rollout' computes swish as one of {sorted(SWISH)}, "
                     f"got {swish!r}")
  if state_in not in ("registers", "smem"):
    raise ValueError(f"kernel 'wgmma-rollout' keeps the state in 'registers' or 'smem', "
                     f"got {state_in!r}")
  trace = None
  if trace_dir is not None and not interpret:
    space = trace_events(h, groups, slots, activations, halves, drawn)
    layers = _step_layout(c, h)[0]
    per_step = 2 * halves * c + (1 + bool(stagger)) * (layers + 1) + 8   # a compute warp group's regions
    trace = trace_option(trace_dir, space, per_step, horizon, block_rows, slots)
  sampled = min(_round_up(s, 16), STATES)   # the columns that hold a state's targets
  out = _batchable(groups, slots, activations, swish, bool(overlap), state_in, bool(piecewise),
                   interpret, trace, halves, stagger, sampled, r if drawn else 0,
                   bool(early_draws) and drawn, bool(swizzled_states), bool(pingpong))(
      halve_ring(packed.ring, stagger) if half_chunks and not halved else packed.ring,
      packed.action_kernel, packed.consts, x, acts, eps)
  return out[:, :, :r, :s]
