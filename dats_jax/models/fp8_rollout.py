"""The whole-horizon TSinf roll-out on fp8 operands (experimental).

:mod:`dats_jax.models.wgmma_rollout` on ``float8_e4m3fn`` operands in place of bf16, float32
accumulation. Hopper's fp8 wgmma multiplies at twice bf16's rate, and a step's weights stream
through the ring in half the bytes (8 chunks of 32 KiB at walker2d sizes against 15). With a
model trained on walker2d-mbbl, fp8 operands on every layer (emulated on the XLA layers) plan
about as well as float32 does: a mean return gap of 1.60 to the float32 plan against 1.35
between two float32 plans from other keys, where an untrained model's plans lose 29.75
(``benchmarks/precision.py --trained``, CPU; benchmarks/README.md).

Layout, at H' (the widest hidden layer rounded up to a multiple of 128, the 128-byte swizzle
of fp8), as :func:`fp8_operands.pack` writes it (re-exported here with the layout's sizes):

- fp8 wgmma takes its B operand K-major only, so every weight block is stored output-major
  ([outputs, inputs], inputs contiguous) and multiplied through a transposed view.
- Layer 0 stays in shared memory for the whole call (it is not streamed): its state rows
  [H', SC] (SC = 64 state columns, the 64-byte swizzle; or 32, the 32-byte swizzle: pack's
  ``state_columns``) and its action rows [H', 32] (the 32-byte swizzle). The
  kernel normalises each state in float32 (consts rows 3 and 4) before rounding it to fp8,
  as the fp8-emulating XLA layers do; rounding the raw state and folding the normaliser into
  the weights, as the bf16 kernel does, would lose up to 2^-4 |x| / std of a state near its
  mean. The actions are normalised and rounded before the call.
- Each hidden layer is H' / 128 ring chunks of [H', 128] (a step's chunk j in slot
  (t C + j) mod slots, as in the bf16 kernel). Not at the bf16 kernel's half scale: halving
  is exact in bf16, but an fp8 weight under 2^-5 would halve into the subnormals and lose
  bits; the swish takes t = h / 2 in one FMA of the product with the halved bias (the
  kernel's ``halved_bias``, the same float32 value).
- The two heads share H' / 128 chunks of [2 SC, 128] outputs (the mean in columns 0 to SC -
  1, the raw log-variance in SC to 2 SC - 1).
- Every bias is added in float32 to the product's accumulator (``Fp8Packed.bias``, consts rows
  5 and 6 for the heads), not carried through the MMA on ones units as in the bf16 kernel: as
  two fp8 parts a bias kept only about 8 bits, and its error flipped enough roundings of the
  activations to fp8 to put the states half as far from the emulation as fp8 puts them from
  float32 (interpreted, biases of about 0.3).
- Whole chunks only (no halves). By default each layer's product is one accumulator, its
  swish after all its MMAs, and the two compute warp groups take turns to issue their layers'
  MMAs (``pingpong``), so that one's swish runs beside the other's products; with ``stagger``
  each layer's product runs in column blocks of 128 outputs, one accumulator each, all issued
  before any is awaited, and block q's swish runs while the later blocks' MMAs do, into the
  other of two activation buffers (3% slower in the planner on an H100). The noise is drawn
  in the kernel from seed words (:mod:`hashed_noise`), the states' buffer as in the bf16
  kernel.
- By default each step's states stay in registers for the next step's layer-0 operand
  (``carry_state``), the noise is drawn while the last hidden layer multiplies
  (``early_draws``, unstaggered), and the planner passes its actions one row a candidate
  (``candidates``: the copy warp group copies each to the candidate's rows). Together they
  took the walker2d TSinf planner from 2.10 to 1.83 ms a plan on an H200 (x0.872, the same
  actions; benchmarks/README.md).
- Options the planner turns on by default (off here): ``paired_draws`` (each noise hash gives
  Box-Muller's cosine and sine, half the hashes) and ``live_hidden`` (each layer's swish for
  the model's units only, fp8 zeros joined on for the padding). Together they took the
  planner from 1.819 to 1.698 ms a plan on an H200 (x0.933). ``narrow_sample`` (the sample
  for S rounded up to 8 columns) is untimed.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from dats_jax.models import poly_swish
from dats_jax.models.ensemble import round_operand
from dats_jax.models.fp8_operands import (  # noqa: F401 - the packing, part of this API
    ACTIONS8, CONST_ROWS, F8, K8, MAX_HIDDEN, NARROW, STATES, Fp8Packed, action_operand,
    candidate_layout_fits, chunk_widths, default_hidden_multiple, default_state_columns,
    drawn_columns, from_candidate_rows, layout_bytes, pack, padded_hidden, to_candidate_rows)
from dats_jax.models.fused_wgmma import (BLOCK_ROWS, HALF, _SHARED_MEMORY_BYTES,
                                         _round_up, fold_vmap_into_members, packed_swish,
                                         packed_swish_emulated, ring_products,
                                         swish_function)
from dats_jax.models.warp_groups import (concat_columns, hand_over_after, horizon_kernel,
                                         mma_turns, noise_scale, row_constant,
                                         spare_trace_regions, steps, trace_option,
                                         warp_group_draws)
from dats_jax.models.wgmma_rollout import STATE_TRANSFORMS

MAX_SLOTS = 4
MEMORY_REGISTERS = 72   # with copy_draws: the copy warp group's registers (it draws the noise),
COMPUTE_REGISTERS = 216  # and the compute warp groups' (2 x 216 + 72 <= 512 a thread's share)
_ALIGN = 1024

def _swish_f16(t):
  """swish(2t) = t + t tanh(t) on packed float16 pairs ("tanh-f16"; Mosaic GPU only:
  :func:`fused_wgmma.packed_swish`): half the tanh instructions of "tanh", and the float16
  pairs convert to fp8 pairs in one cvt.rn.satfinite.e4m3x2.f16x2 (bf16 pairs have no such
  conversion before PTX ISA 9.2). t beyond float16's range (|t| > 65504) rounds to an
  infinity, and swish(-inf) is NaN."""
  return packed_swish(t, jnp.float16)


SWISH_FP8 = ("tanh", "exact", "tanh-f16")   # the fp8 kernel's swish forms, its default first
# and the kernel's experiments beside them, not offered to the planner: each slower and further
# from float32 (poly_swish; benchmarks/README.md, 2026-12-25, third session)
SWISH_FP8_KERNEL = SWISH_FP8 + ("poly-f16", "half-poly", "linear", "zero")
# "linear" and "zero": ablations, not models. "linear": y = 2t = h, the pre-activation itself
# (one add where "tanh" takes a MUFU tanh and an FMA), so that timing it bounds what any
# cheaper swish could save (H200, c5b989d: x0.911 of "tanh"'s kernel time); the states are
# those of the same MLP without activations. "zero": every activation 0 (the accumulator
# read and dropped, a constant stored: no arithmetic and no conversion, the stores kept), so
# that "linear" against "zero" times the arithmetic and conversion apart from the stores; the
# states are those of an MLP whose hidden activations are all 0


def _linear(t):
  """h = 2t: the "linear" ablation's activation (no swish)."""
  return t + t


def _zero(t, interpret: bool = True):
  """0 in fp8: the "zero" ablation's activation (on the GPU laid out as the accumulator, since
  Mosaic GPU stores no splat constant to a tiled buffer)."""
  z = jnp.zeros(t.shape, F8)
  return z if interpret else plgpu.layout_cast(z, plgpu.Layout.WGMMA)


def _swish(swish: str, interpret: bool):
  """The fp8 kernel's activation of t = h / 2 for a SWISH_FP8_KERNEL name but "half-poly"."""
  if swish == "tanh-f16":
    if interpret:
      return functools.partial(packed_swish_emulated, dtype=jnp.float16)
    return _swish_f16
  if swish == "poly-f16":
    return poly_swish.swish_emulated if interpret else poly_swish.swish_packed
  if swish == "linear":
    return _linear
  if swish == "zero":
    return functools.partial(_zero, interpret=interpret)
  return swish_function(swish, interpret)


def swish_pieces(swish: str, width: int, interpret: bool):
  """[(start, width, activation)]: the column pieces of a layer's [64, width] product and
  the SWISH_FP8_KERNEL activation of each. "half-poly": the first half through "tanh" (one
  MUFU an element) and the second through "poly-f16" (FMA pipes only), so that the two pipes
  share the work, where the halves are whole 128-column swizzle atoms (width 256);
  "poly-f16" throughout narrower."""
  if swish != "half-poly":
    return [(0, width, _swish(swish, interpret))]
  if width % (2 * K8):
    return [(0, width, _swish("poly-f16", interpret))]
  half = width // 2
  return [(0, half, _swish("tanh", interpret)), (half, half, _swish("poly-f16", interpret))]


def _transforms(minor_bytes: int):
  """Tiling and swizzle of an fp8 shared-memory operand whose rows are ``minor_bytes`` wide."""
  return plgpu.TilingTransform((8, minor_bytes)), plgpu.SwizzleTransform(minor_bytes)


def takes_turns(stagger: bool, pingpong: bool | None) -> bool:
  """Whether :func:`rollout_sampled` has its compute warp groups take turns: ``pingpong``, or
  where None, unstaggered."""
  return not stagger if pingpong is None else bool(pingpong)


def draws_early(early_draws: bool | None, stagger: bool, copy_draws: bool = False) -> bool:
  """:func:`rollout_sampled`'s ``early_draws`` resolved: None is on where unstaggered without
  copy_draws."""
  return not (stagger or copy_draws) if early_draws is None else bool(early_draws)


def carries_state(carry_state: bool, obs_size: int, state_columns: int) -> bool:
  """Whether :func:`rollout_sampled` carries its states (``carry_state``): only where the
  drawn columns (S rounded up to 16) fill the state columns, since a narrower fp8 slice of
  the layer-0 operand would split its tiles."""
  return bool(carry_state) and drawn_columns(obs_size, state_columns) == state_columns


def _shared_bytes(h: int, groups: int, slots: int, layers: int = 3,
                  stagger: bool = False, copy_columns: int = 0,
                  state_columns: int = STATES) -> int:
  """Shared memory of one instance: actions, seed words, ring, layer 0, constants, biases,
  the float32 states, the rounded states, the activations (two buffers with ``stagger``),
  the copy warp group's draws (``copy_columns`` float32 columns a row; a 512-byte stand-in without);
  each buffer on a 1 KiB boundary."""
  rows, sc = groups * BLOCK_ROWS, state_columns
  buffers = [rows * ACTIONS8, 4 * 2 * sc, slots * h * K8, h * sc, h * ACTIONS8,
             4 * CONST_ROWS * sc, 4 * (layers + 1) * h, 4 * rows * sc, rows * sc,
             (1 + stagger) * rows * h, 4 * rows * copy_columns or 4 * 8 * 16]
  return sum(_round_up(b, _ALIGN) for b in buffers) + 512


def _slots(h: int, groups: int, c: int, layers: int = 3, stagger: bool = False,
           copy_columns: int = 0, state_columns: int = STATES) -> int:
  """Ring slots by default: at 128 rows (two compute warp groups) 2 where C is even; else
  the most (2 to MAX_SLOTS, at most C) that fit shared memory and divide C, else the most that
  fit, as in the bf16 kernel. More slots were no faster at 128 rows: on an H100 at walker2d
  sizes (C = 8) 2 slots took 0.816 ms a roll-out and 3 slots (three steps a loop body) 1.127
  ms (benchmarks/results/fp8_h100_43081bd/); with 32 state columns on an H200 4 slots took
  x1.017 of 2 slots' time (0.906 against 0.891 ms, one call: turns_fp8_h200_83a6984/)."""
  if groups == 2 and c % 2 == 0:
    return 2
  fits = [n for n in range(2, max(2, min(MAX_SLOTS, c)) + 1)
          if _shared_bytes(h, groups, n, layers, stagger, copy_columns, state_columns)
          <= _SHARED_MEMORY_BYTES] or [2]
  return max(fits, key=lambda n: (c % n == 0, n))


def _kernel_call(ring, first, action, consts, bias, x0, actions, seeds, *, groups: int,
                 slots: int, layers: int, swish: str, sampled: int, drawn: int,
                 interpret: bool, stagger: bool = False,
                 trace: tuple[str, int] | None = None, halved_bias: bool = True,
                 clip: bool = False, pingpong: bool = False, copy_draws: bool = False,
                 swizzle: int = K8, carry_state: bool = False, early_draws: bool = False,
                 repeats: int = 1, paired_draws: bool = False, live: int | None = None,
                 sample_columns: int | None = None):
  """The pallas kernel: member k's rows through H steps -> states [K, H, R', SC] float32.

  Warp-specialised as the bf16 kernel: ``groups`` compute warp groups of 64 rows, one more
  issuing the TMA copies (the start states, layer 0, the constants and seed words once; each
  step's actions and ring chunks). ``drawn``: a member's rows R (the draws' counters).

  ``stagger``: each layer's product in column blocks of 128 outputs, one accumulator each,
  all issued at once; block q's swish runs while the later blocks' MMAs do, and stores to the
  other of two activation buffers (the pending MMAs read the layer's input from the first).
  Off: one accumulator a layer, its swish after all its MMAs. ``trace`` = (directory, events):
  each warp group records its named regions, as the bf16 kernel's ``trace``. ``halved_bias``:
  ``bias`` holds the hidden biases halved, so t = h / 2 is one FMA of the product (the same
  float32 value: halving is exact); ``clip``: clip the activations to fp8's range before the
  conversion (as the emulation's round_operand does) rather than trust its saturation
  (Mosaic GPU converts float32 and float16 pairs to fp8 with cvt.rn.satfinite, which clips
  as round_operand does; the interpreter always clips: XLA's conversion does not).

  ``pingpong`` (two compute warp groups): the warp groups take turns to issue their layers'
  MMAs (warp group 0 layer n, then 1 layer n, then 0 layer n + 1, ...; a barrier each way), so
  that one's swish runs while the tensor cores multiply the other's layer, rather than both
  multiplying and then both activating at once (the ring keeps them a layer apart at most).

  ``copy_draws``: the copy warp group draws each step's noise (step 0's before the loop, step
  t's once step t's third ring chunk is on its way, after the compute warp groups have read
  step t - 1's) into a shared-memory buffer, which the compute warp groups read instead of
  drawing the noise themselves (the same draws: :func:`warp_groups.warp_group_draws`).

  ``swizzle``: the ring's and the activations' swizzle in bytes, 128 or 32 (the narrow
  layout's, where each product's N is H' and a layer's last chunk multiplies only its
  :func:`chunk_widths` inputs).

  ``carry_state``: each compute warp group keeps its rows' sampled state columns in registers
  from step to step (the step loop's carry) and writes the next step's layer-0 operand (the
  state normalised and rounded to fp8) right after drawing the step's states, under the same
  fence as the states' own store; off, each step reads its states back from the staged output
  and rounds them there ("states_in", about 1,300 cycles a step in the trace at 83a6984). The
  same numbers either way. ``early_draws`` (unstaggered, the noise drawn by the compute warp
  groups): each step's noise is drawn once the last hidden layer's MMAs are issued, while they
  run, not after the heads (the same draws).

  ``live``: the hidden columns that hold units (a multiple of 8; None: all H'). Each layer's
  activations are computed for those only and the padding's stored as fp8 zeros (what its
  zero weights and biases give: swish(0) = 0), unstaggered.

  ``sample_columns``: the state columns each step's sample computes (a multiple of 8, at most
  ``sampled``; None: ``sampled``); the drawn columns beyond keep their last values (the start
  states' zero padding), which only zero weights read.

  ``repeats`` > 1: the candidate layout. ``actions`` [K, H, R' / repeats, 32] holds one row a
  candidate, and each block of B rows holds B / repeats candidates ``repeats`` times over: row
  j B / repeats + c of block b is candidate b B / repeats + c's j-th row, whose action rows the
  copy warp group copies ``repeats`` times into the block's actions (the operand written is
  ``repeats`` times smaller). Its draws are those of row (b B / repeats + c) repeats + j, so the
  states are those of the row layout, rows permuted (:func:`to_candidate_rows`).

  ``paired_draws``: each hash gives two draws, Box-Muller's cosine and sine (half the hashes,
  logs and reciprocal square roots of a step's draws; :func:`hashed_noise.kernel_noise`'s
  ``paired``): other numbers than unpaired draws, the same distribution."""
  k, cs, h, _ = ring.shape
  sc = first.shape[-1]                # state columns (STATES or half)
  heads_n = 2 * sc                    # the heads' outputs: mean, then raw log-variance
  widths = chunk_widths(h)            # each ring chunk's inputs (K)
  per = len(widths)                   # ring chunks of a hidden layer (and of the heads)
  horizon, r = actions.shape[1], x0.shape[1]
  block = groups * BLOCK_ROWS
  per_block = block // repeats        # candidates a block (the candidate layout: repeats > 1)
  f32 = jnp.float32
  layout = plgpu.Layout.WGMMA
  chunk_rows = [h] * (cs - per) + [heads_n] * per
  live = h if live is None or stagger else live
  share = k // actions.shape[0]       # members reading each action operand (1, or all K)
  sample_w = sampled if sample_columns is None else sample_columns

  def load(ref, idx, layout=layout):
    if interpret:
      return ref.at[idx][...]
    return plgpu.load(ref, (idx,), layout=layout, optimized=False)

  def body(ring_g, first_g, action_g, consts_g, bias_g, x0_g, act_g, seeds_g, out_g):
    member, row_block = lax.axis_index("k"), lax.axis_index("r")
    wg = lax.axis_index("wg")
    rows = pl.ds(row_block * block, block)

    def scoped(a_s, n_s, ring_s, first_s, action_s, consts_s, bias_s, out_s, x_s, h_s,
               loaded, ready, consumed, a_ready, a_free, turn, e_s, e_ready, e_free,
               *scratch):
      def slot(phase, j):
        return (phase * cs + j) % slots

      def draws_of(t, g):
        """Step t's noise [64, sampled] for compute warp group g's rows."""
        def candidate_row(i):             # the candidate layout: the row layout's draws
          in_block = i + g * BLOCK_ROWS
          j = in_block >> (per_block.bit_length() - 1)
          return (row_block * per_block + (in_block & (per_block - 1))) * repeats + j
        return warp_group_draws(t, drawn, row_block * block + g * BLOCK_ROWS, n_s, load,
                                layout, sampled, interpret,
                                candidate_row if repeats > 1 else None, paired_draws)

      def draw_in_copy_group(t, first: bool = False):
        """The copy warp group: step t's noise into the buffer, once the compute warp groups
        have read step t - 1's (``first``: step 0, before the loop)."""
        if not first:
          with jax.named_scope("draws_free_wait"):
            plgpu.barrier_wait(e_free.at[0])
        with jax.named_scope("draws"):
          for g in range(groups):
            e_s.at[pl.ds(g * BLOCK_ROWS, BLOCK_ROWS)][...] = draws_of(t, g)
        plgpu.barrier_arrive(e_ready.at[0])

      @pl.when(wg == groups)
      def _memory():
        if groups > 1:
          plgpu.set_max_registers(MEMORY_REGISTERS if copy_draws else 40, action="decrease")
        for src, dst in ((x0_g.at[member, rows], out_s), (first_g.at[member], first_s),
                         (action_g.at[member], action_s), (consts_g.at[member], consts_s),
                         (bias_g.at[member], bias_s), (seeds_g.at[member], n_s)):
          plgpu.copy_gmem_to_smem(src, dst, loaded.at[0])
        if copy_draws:
          plgpu.barrier_wait(loaded.at[0])        # the seed words
          draw_in_copy_group(0, first=True)

        def step(t, phase, carry):
          @pl.when(t > 0)
          def _():
            with jax.named_scope("actions_free_wait"):
              plgpu.barrier_wait(a_free.at[0])
          if repeats == 1:
            plgpu.copy_gmem_to_smem(act_g.at[member // share, t, rows], a_s, a_ready.at[0])
          else:                   # the block's candidates, once for each of their rows
            src = act_g.at[member // share, t, pl.ds(row_block * per_block, per_block)]
            for j in range(repeats):
              plgpu.copy_gmem_to_smem(src, a_s.at[pl.ds(j * per_block, per_block)],
                                      a_ready.at[0])
          for j in range(cs):
            s = slot(phase, j)
            if j < slots:           # the slot's last chunk is done with it (if it had one:
              @pl.when(t * cs + j >= slots)     # with C < slots, not before step 1)
              def _():
                with jax.named_scope("slot_wait"):
                  plgpu.barrier_wait(consumed.at[s])
            else:
              with jax.named_scope("slot_wait"):
                plgpu.barrier_wait(consumed.at[s])
            n = chunk_rows[j]
            plgpu.copy_gmem_to_smem(ring_g.at[member, j].at[pl.ds(0, n)],
                                    ring_s.at[s].at[pl.ds(0, n)], ready.at[s])
            if copy_draws and j == min(2, cs - 1):   # the compute warp groups are in step t

              @pl.when(t > 0)
              def _():
                draw_in_copy_group(t)
          return carry

        steps(step, horizon, cs, slots)
        for f in range(max(horizon * cs, slots), horizon * cs + slots):   # each slot's last use
          plgpu.barrier_wait(consumed.at[f % slots])
        plgpu.barrier_wait(a_free.at[0])
        if copy_draws:
          plgpu.barrier_wait(e_free.at[0])        # the last step's draws are read

      @pl.when(wg < groups)
      def _compute():
        if groups > 1:
          plgpu.set_max_registers(COMPUTE_REGISTERS if copy_draws else 232,
                                  action="increase")
        mine = pl.ds(wg * BLOCK_ROWS, BLOCK_ROWS)
        plgpu.barrier_wait(loaded.at[0])
        spare = {ref.shape: ref.at[wg] for ref in scratch}   # interpreter only: B transposed

        def b_operand(ref, inputs=None):
          """The K-major block ``ref`` [N, K'] (its first ``inputs`` columns, if given) as
          wgmma's B operand [K', N]."""
          if inputs is not None and inputs != ref.shape[1]:
            ref = ref.at[:, pl.ds(0, inputs)]
          if not interpret:
            return plgpu.transpose_ref(ref, (1, 0))
          dst = spare[(groups, *ref.shape[::-1])]    # the interpreter takes no transposed refs
          dst[...] = ref[...].T
          return dst

        def column(n, width=sc):               # constant n (CONST_ROWS) on every row
          return row_constant(load, consts_s, n, layout, width)

        def draws(t):
          if not copy_draws:
            return draws_of(t, wg)
          with jax.named_scope("draws_wait"):
            plgpu.barrier_wait(e_ready.at[0])
          eps = load(e_s, mine)
          plgpu.barrier_arrive(e_free.at[0])
          return eps

        my_turn, pass_turn, last_turn = mma_turns(turn, wg, pingpong and groups == 2)

        def buffer(b):                         # this warp group's activation buffer b
          return h_s.at[b].at[mine] if stagger else h_s.at[mine]

        def activate(out, n, dst, start=0):
          """Stores swish(out + layer n's bias) in fp8 to dst's columns from ``start`` (out
          [64, W]; each piece's activation takes t = h / 2: :func:`swish_pieces`). With
          ``live`` columns < H' (one piece, the whole width): the bias, t and the swish of
          those only, fp8 zeros joined on for the padding (swish(0 + 0) = 0)."""
          width = out.shape[1]
          pieces = swish_pieces(swish, width, interpret)
          cols = live if live < width == h and len(pieces) == 1 else width
          with jax.named_scope("bias"):
            b = load(bias_s.at[n], pl.ds(start, cols), layout.reduce(0))
            b = lax.broadcast_in_dim(b, (BLOCK_ROWS, cols), (1,))
          with jax.named_scope("swish"):
            o = out if cols == width else out[:, :cols]
            t = o * HALF + b if halved_bias else HALF * (o + b)
            to_f8 = lambda y: round_operand(y, F8) if clip or interpret else y.astype(F8)  # noqa: E731
            if cols < width:
              y = to_f8(pieces[0][2](t))
              dst[...] = concat_columns(y, _zero(out[:, cols:], interpret), interpret)
              return
            for lo, n_cols, fn in pieces:
              y = fn(t if n_cols == width else t[:, lo:lo + n_cols])
              target = dst if n_cols == h else dst.at[:, pl.ds(start + lo, n_cols)]
              target[...] = to_f8(y)

        def blocks(src_slots, operands, n, dst, t=None):
          """With ``stagger``: layer n's product in ``per`` column blocks of K8 outputs.
          ``operands(q)`` lists block q's (A, K-major B) pairs, issued for every block before
          any is awaited; ``src_slots``: the ring slots they read (released once their MMAs
          are done, before the last block's swish), where each of ``operands(q)``'s pairs is
          one chunk's. Stores swish(block q) to dst's columns q K8.. ``t``: the step, for
          its first layer (``my_turn``: :func:`warp_groups.mma_turns`)."""
          def run(*accs):
            my_turn(t)
            for q, acc in enumerate(accs):
              for i, (a, b) in enumerate(operands(q)):
                if q == 0 and src_slots:
                  with jax.named_scope("chunk_wait"):
                    plgpu.barrier_wait(ready.at[src_slots[i]])
                plgpu.wgmma(acc, a, b_operand(b))
            pass_turn()
            groups_each = len(operands(0))
            for q, acc in enumerate(accs[:-1]):
              with jax.named_scope("mma_wait"):
                out = plgpu.wgmma_accumulator_load(acc, wait_n=(per - 1 - q) * groups_each)
              activate(out, n, dst, q * K8)
            for i, s_i in enumerate(src_slots):       # chunk i's last MMA: block per - 1's
              with jax.named_scope("mma_drain"):
                plgpu.wgmma_wait(groups_each - 1 - i)
              plgpu.barrier_arrive(consumed.at[s_i])
            with jax.named_scope("mma_drain"):
              out = plgpu.wgmma_accumulator_load(accs[-1], wait_n=0)
            activate(out, n, dst, (per - 1) * K8)
            plgpu.commit_smem()
          pl.run_scoped(run, *[plgpu.ACC((BLOCK_ROWS, K8), f32)] * per)

        def layer0_operand(state):
          """x_s's rows of this warp group from the states [64, SC]: normalised, rounded to
          fp8."""
          x_s.at[mine][...] = round_operand((state - column(3)) * column(4), F8)

        def step(t, phase, carry):
          with jax.named_scope("actions_wait"):
            plgpu.barrier_wait(a_ready.at[0])
          if carry_state:
            state = carry                  # [64, SC]: x_s holds this step's operand
          else:
            with jax.named_scope("states_in"):
              state = load(out_s, mine)                   # the last step's states, float32
              layer0_operand(state)
              plgpu.commit_smem()
          early = []                       # early_draws: this step's noise, once drawn

          if stagger:
            rows_of = lambda ref, q: ref.at[pl.ds(q * K8, K8)]      # noqa: E731
            blocks([], lambda q: [(x_s.at[mine], rows_of(first_s, q)),
                                  (a_s.at[mine], rows_of(action_s, q))], 0, buffer(0), t)
            plgpu.barrier_arrive(a_free.at[0])
            for n in range(layers):
              src, chunk = buffer(n % 2), [slot(phase, n * per + i) for i in range(per)]
              blocks(chunk, lambda q, src=src, chunk=chunk: [
                  (src.at[:, pl.ds(i * K8, K8)], rows_of(ring_s.at[chunk[i]], q))
                  for i in range(per)], n + 1, buffer((n + 1) % 2))
          else:
            def layer0(acc):
              my_turn(t)
              plgpu.wgmma(acc, x_s.at[mine], b_operand(first_s))
              plgpu.wgmma(acc, a_s.at[mine], b_operand(action_s))
              pass_turn()
              plgpu.wgmma_wait(0)
              return acc[...]
            out = pl.run_scoped(layer0, plgpu.ACC((BLOCK_ROWS, h), f32))
            plgpu.barrier_arrive(a_free.at[0])
            activate(out, 0, buffer(0))
            plgpu.commit_smem()
            for n in range(layers):
              def hidden(acc, n=n):
                items = [(slot(phase, n * per + i),
                          lambda wr, i=i: [(h_s.at[mine].at[:, pl.ds(i * K8, widths[i])],
                                            b_operand(wr, widths[i]))]) for i in range(per)]
                my_turn()
                eps = []

                def draw_early():
                  with jax.named_scope("draws"):
                    eps.append(draws(t))
                early_now = early_draws and n == layers - 1   # while the last layer multiplies
                ring_products(acc, items, ring_s, ready, consumed, True,
                              draw_early if early_now else None,
                              after={hand_over_after(per, slots): pass_turn})
                return (acc[...], *eps)
              out, *eps = pl.run_scoped(hidden, plgpu.ACC((BLOCK_ROWS, h), f32))
              early += eps
              activate(out, n + 1, buffer(0))
              plgpu.commit_smem()
          last = buffer(layers % 2)                     # the last hidden layer's activations

          def heads(acc):
            items = [(slot(phase, layers * per + i),
                      lambda wr, i=i: [(last.at[:, pl.ds(i * K8, widths[i])],
                                        b_operand(wr.at[pl.ds(0, heads_n)], widths[i]))])
                     for i in range(per)]
            my_turn()
            ring_products(acc, items, ring_s, ready, consumed, True,
                          after={hand_over_after(per, slots): pass_turn})
            return acc[...]
          both = pl.run_scoped(heads, plgpu.ACC((BLOCK_ROWS, heads_n), f32))
          with jax.named_scope("sample"):
            w = sample_w
            cut = lambda v: v if v.shape[1] == w else v[:, :w]  # noqa: E731
            mean = cut(both[:, :sc]) + column(5, w)
            raw = cut(both[:, sc:]) + column(6, w)
            scale = noise_scale(raw, column(0, w), column(1, w))
            eps = early[0] if early else draws(t)
            noisy = cut(state) * column(2, w) + mean + scale * cut(eps)
            if w < sampled:                       # the padding's columns as they were
              noisy = concat_columns(noisy, state[:, w:sampled], interpret)
          with jax.named_scope("states_out_wait"):
            plgpu.wait_smem_to_gmem(0)            # step t - 1's states have left out_s
          with jax.named_scope("states_out"):
            if sampled == sc:
              out_s.at[mine][...] = noisy
            else:
              out_s.at[mine].at[:, pl.ds(0, sampled)][...] = noisy
            if carry_state:                       # step t + 1's operand (layer 0 is done
              layer0_operand(noisy)               # with step t's: its MMAs were awaited)
            plgpu.commit_smem()
            plgpu.copy_smem_to_gmem(out_s.at[mine], out_g.at[
                member, t, pl.ds(row_block * block + wg * BLOCK_ROWS, BLOCK_ROWS)])
          return noisy if carry_state else carry

        first = None
        if carry_state:                           # step 0's operand, and its states
          with jax.named_scope("states_in"):
            state = load(out_s, mine)
            layer0_operand(state)
            plgpu.commit_smem()
            first = state
        steps(step, horizon, cs, slots, first)
        last_turn()
        plgpu.wait_smem_to_gmem(0)

    scratch = []
    if interpret:                         # B operands transposed, a warp group's own each
      scratch = [plgpu.SMEM((groups, *shape), F8) for shape in
                 sorted({(K8, h), (K8, heads_n), (sc, h), (ACTIONS8, h), (sc, K8),
                         (ACTIONS8, K8), (widths[-1], h), (widths[-1], heads_n)})]
    pl.run_scoped(
        scoped,
        plgpu.SMEM((block, ACTIONS8), F8, transforms=_transforms(ACTIONS8)),
        plgpu.SMEM((2, sc), jnp.uint32),
        plgpu.SMEM((slots, h, K8), F8, transforms=_transforms(swizzle)),
        plgpu.SMEM((h, sc), F8, transforms=_transforms(sc)),
        plgpu.SMEM((h, ACTIONS8), F8, transforms=_transforms(ACTIONS8)),
        plgpu.SMEM((CONST_ROWS, sc), f32),
        plgpu.SMEM((layers + 1, h), f32),
        plgpu.SMEM((block, sc), f32, transforms=STATE_TRANSFORMS),
        plgpu.SMEM((block, sc), F8, transforms=_transforms(sc)),
        plgpu.SMEM((2, block, h) if stagger else (block, h), F8,
                   transforms=_transforms(swizzle)),
        plgpu.Barrier(num_arrivals=6, num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=slots),
        plgpu.Barrier(num_arrivals=groups, num_barriers=slots),
        plgpu.Barrier(num_arrivals=repeats, num_barriers=1),
        plgpu.Barrier(num_arrivals=groups, num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=2),
        plgpu.SMEM((block, sampled) if copy_draws else (8, 16), f32,
                   transforms=STATE_TRANSFORMS),
        plgpu.Barrier(num_arrivals=1, num_barriers=1),
        plgpu.Barrier(num_arrivals=groups, num_barriers=1),
        *scratch,
        collective_axes="wg",
    )

  return horizon_kernel(body, k, horizon, r, block, groups, trace, interpret, sc)(
      ring, first, action, consts, bias, x0, actions, seeds)


@functools.lru_cache(maxsize=None)
def _batchable(groups: int, slots: int, layers: int, swish: str, sampled: int, drawn: int,
               interpret: bool, stagger: bool, trace: tuple[str, int] | None = None,
               halved_bias: bool = True, clip: bool = False, pingpong: bool = False,
               copy_draws: bool = False, swizzle: int = K8, carry_state: bool = False,
               early_draws: bool = False, repeats: int = 1, paired_draws: bool = False,
               live: int | None = None, sample_columns: int | None = None):
  """The kernel with vmapped axes (seeds) folded into the member axis."""
  return fold_vmap_into_members(
      lambda *args: _kernel_call(*args, groups=groups, slots=slots, layers=layers, swish=swish,
                                 sampled=sampled, drawn=drawn, interpret=interpret,
                                 stagger=stagger, trace=trace, halved_bias=halved_bias,
                                 clip=clip, pingpong=pingpong, copy_draws=copy_draws,
                                 swizzle=swizzle, carry_state=carry_state,
                                 early_draws=early_draws, repeats=repeats,
                                 paired_draws=paired_draws, live=live,
                                 sample_columns=sample_columns))


def trace_events(h: int, groups: int, slots: int, layers: int = 3, stagger: bool = False,
                 copy_columns: int = 0, state_columns: int = STATES) -> int:
  """How many regions each warp group can record in the shared memory the kernel leaves spare
  (:func:`warp_groups.spare_trace_regions`)."""
  return spare_trace_regions(_shared_bytes(h, groups, slots, layers, stagger, copy_columns,
                                           state_columns), groups)


def trace_regions_per_step(h: int, layers: int = 3) -> int:
  """A bound on the regions a compute warp group records a step: actions_wait, states_in,
  sample, draws_wait (with copy_draws) or draws (early_draws), states_out_wait and
  states_out; for each layer, layer
  0 and the heads included, up to 5 a ring chunk (chunk_wait, mma_wait, mma_drain, bias,
  swish) and 2 more (turn_wait among them)."""
  return 7 + (layers + 2) * (5 * len(chunk_widths(h)) + 2)


@functools.partial(jax.jit, static_argnames=("block_rows", "slots", "swish", "stagger",
                                             "interpret", "trace_dir", "halved_bias", "clip",
                                             "pingpong", "copy_draws", "swizzle",
                                             "carry_state", "early_draws", "candidates",
                                             "paired_draws", "live_hidden",
                                             "narrow_sample"))
def rollout_sampled(packed: Fp8Packed, x0: jax.Array, actions: jax.Array, seeds: jax.Array,
                    block_rows: int = 128, slots: int | None = None, swish: str = "tanh",
                    stagger: bool = False, interpret: bool | None = None,
                    trace_dir: str | None = None, halved_bias: bool = True,
                    clip: bool = False, pingpong: bool | None = None,
                    copy_draws: bool = False, swizzle: int | None = None,
                    carry_state: bool = True, early_draws: bool | None = None,
                    candidates: bool = False, paired_draws: bool = False,
                    live_hidden: int | None = None,
                    narrow_sample: bool = False) -> jax.Array:
  """States [K, H, R, S]: member k's R rows rolled through H actions, sampling its Gaussian
  on fp8 operands, the noise drawn in the kernel.

  Step t: next = from_targets(s, mean_k + exp(logvar_k / 2) * eps) with eps member k's
  draws (:func:`hashed_noise.kernel_noise` of ``seeds``), as the bf16 kernel
  (:func:`wgmma_rollout.rollout_sampled`) draws them.

  Args:
    packed: from :func:`pack`.
    x0: start states [K, R, S] float32. actions: [K, H, R, A] (raw).
    seeds: [K, 2] uint32 (:func:`hashed_noise.noise_seeds`).
    block_rows: 64 or 128 rows an instance (one or two compute warp groups).
    slots: ring slots (None: the most that fit, those dividing a step's chunks first).
    swish: "tanh", "exact" (:data:`fused_wgmma.SWISH`), "tanh-f16" (t rounded to float16,
      tanh and FMA on packed float16 pairs: half the tanh instructions; :func:`_swish_f16`;
      experimental), "poly-f16" (a polynomial on float16 pairs, no MUFU instruction:
      :mod:`poly_swish`) or "half-poly" (half a layer's columns each way:
      :func:`swish_pieces`); those two are experiments, not for planning: on an H200
      (778466f) the kernel took x1.052 and x0.968 of "tanh"'s time and its planner x1.134 and
      x1.019, with the states 4x and 2.5x as far from float32 after a step (5.6e-3 and 3.5e-3
      against 1.4e-3; the same 4x interpreted: the polynomial's error is smooth in t, so it
      adds up over a layer's inputs where fp8's roundings do not). "linear" and "zero" are
      ablations (no activation; every activation 0: :data:`SWISH_FP8_KERNEL`), to time what
      the swish costs.
    stagger: each layer in column blocks of 128 outputs, a block's swish beside the later
      blocks' MMAs (two activation buffers; :func:`_kernel_call`); False (the default since
      2026-12-25, with ``pingpong``): a layer's swish after all its MMAs. In the planner
      (H100, 49f3c9a) unstaggered with turns took 2.261 ms a plan against staggered's 2.337
      (x0.968, faster in 10/10 rounds, the same actions).
    interpret: run in the Mosaic GPU interpreter (None: off a GPU).
    trace_dir: on the GPU, each call writes its warp groups' named regions (actions_wait,
      chunk_wait, mma_wait, swish, slot_wait, ...; clock cycles at entry and exit) to a Chrome
      trace in this directory (Mosaic GPU's profiler, in the spare shared memory:
      :func:`trace_events` regions a warp group); ValueError if the horizon's do not fit.
    halved_bias, clip: activation arithmetic (:func:`_kernel_call`). On an H100 (33bf29d)
      halved biases took the kernel from 0.763 to 0.747 ms and no clip to 0.737 ms (faster in
      7 and 6 of 10 rounds; benchmarks/results/fp8_variants_h100_33bf29d/).
    pingpong: at 128 rows, the two compute warp groups take turns to issue their layers' MMAs
      (:func:`_kernel_call`); None: where unstaggered. On an H100 (d252e0b, 8 and 10 rounds)
      unstaggered with turns took 0.707 and 0.844 ms against 0.726 (unstaggered alone) and
      0.725 / 0.871 (staggered); staggered with turns 0.734 (benchmarks/results/
      fp8_turns_h100_d252e0b/).
    copy_draws: the copy warp group draws the noise, and the compute warp groups read it from
      shared memory (:func:`_kernel_call`; the same draws). No faster: 0.905 against 0.871 ms
      (same call as above); experimental.
    swizzle: the ring's and the activations' swizzle in bytes, 128 or 32 (None: 128, or 32
      for a narrow H' from ``pack(..., hidden_multiple=NARROW)``, which needs it: Mosaic GPU
      slices a tiled operand only at whole tiles, and a wgmma's two operands must share a
      swizzle); 32 at H' 256 times the narrow layout's swizzle alone (H200, c5b989d: x1.012
      of 128's kernel time, where the narrow layout took x0.969). Unstaggered only.
    carry_state, early_draws: each step's states kept in registers for the next step's
      layer-0 operand (the default; only where the drawn columns fill the state columns,
      16 < S and S rounded up to 16 = SC: a narrower fp8 slice would split the operand's
      tiles), and the noise drawn while the last hidden layer
      multiplies (None: where unstaggered without ``copy_draws``, the only place it runs)
      (:func:`_kernel_call`; the same numbers). On an H200 (686685f; walker2d sizes, the
      narrow layout, 32 state columns, 10 rounds) the kernel took 0.710 ms with the states
      carried, 0.702 with the early draws and 0.684 with both against 0.745 without (x0.918,
      faster in 10/10 rounds), and the target planner 1.880 against 2.091 ms a plan (x0.899,
      10/10 rounds, the same actions): benchmarks/results/carry_h200_686685f/.
    candidates: the candidate layout: x0 [K, N, Q, S] (member k's Q rows of each of N
      candidates) and actions [K, H, N, A] (one sequence a candidate, shared by its rows; or
      [1, H, N, A], shared by every member too: one action operand for all, the planner's
      case) -> states [K, H, N, Q, S]. The kernel's action operand is then Q times smaller (one row
      a candidate, copied to its Q rows in the kernel: :func:`_kernel_call`'s ``repeats``),
      and the states are those of the row layout given x0.reshape(K, N Q, S) and the actions
      repeated Q times (the same draws); Q a power of two with block_rows / Q a multiple of
      8 (:func:`candidate_layout_fits`). The target planner took x0.944 of the row layout's
      time with it (H200, 686685f: 1.973 against 2.091 ms a plan, 10/10 rounds, the same
      actions).
    paired_draws: each hash gives two draws (Box-Muller's cosine and sine), half the hashes
      of a step's draws: the draws are :func:`hashed_noise.kernel_noise`'s with
      ``paired`` = S rounded up to 16 (the drawn columns), not the unpaired ones.
    live_hidden: the model's widest hidden layer (units): each layer's swish is computed for
      those columns only (rounded up to 8) and the padding up to H' is stored as zeros, the
      same numbers (its weights and biases are zero, and swish(0) = 0); None: every column
      activated. Unstaggered only (staggered ignores it).
    narrow_sample: each step's sample (noise scale, mean, next state) computed for S rounded
      up to 8 columns only, not all the drawn columns (walker2d: 24 of 32); the same states.
  """
  if block_rows not in (BLOCK_ROWS, 2 * BLOCK_ROWS):
    raise ValueError(f"the fp8 roll-out takes block_rows 64 or 128, got {block_rows}")
  if swish not in SWISH_FP8_KERNEL:
    raise ValueError(f"the fp8 roll-out computes swish as one of "
                     f"{', '.join(SWISH_FP8_KERNEL)}, got {swish!r}")
  if seeds.shape[-1:] != (2,) or seeds.dtype != jnp.uint32 or seeds.ndim != 2:
    raise ValueError(f"the fp8 roll-out draws its noise from seed words [K, 2] uint32 "
                     f"(hashed_noise.noise_seeds); got {seeds.dtype}{list(seeds.shape)}")
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  k, c, h, _ = packed.ring.shape
  per = len(chunk_widths(h))
  layers = c // per - 1
  if swizzle not in (None, K8, NARROW) or (h % K8 and swizzle == K8):
    raise ValueError(f"the fp8 roll-out swizzles its ring by {K8} or {NARROW} bytes, and by "
                     f"{NARROW} where the padded hidden width ({h}) is no multiple of {K8}; "
                     f"got {swizzle}")
  swizzle = layout_bytes(h, swizzle)
  if stagger and swizzle != K8:
    raise ValueError("the fp8 roll-out staggers its column blocks at the 128-byte swizzle "
                     "only (hidden_multiple 128, swizzle None or 128)")
  groups = block_rows // BLOCK_ROWS
  stagger = bool(stagger)
  early_draws = draws_early(early_draws, stagger, copy_draws)
  if early_draws and (stagger or copy_draws):
    raise ValueError("the fp8 roll-out draws early (early_draws) unstaggered and without "
                     "copy_draws only")
  pingpong = takes_turns(stagger, pingpong)
  sc = packed.first.shape[-1]                          # state columns (pack's state_columns)
  if x0.shape[-1] > sc:
    raise ValueError(f"the fp8 roll-out was packed for at most {sc} state dimensions, got "
                     f"{x0.shape[-1]}")
  sampled = drawn_columns(x0.shape[-1], sc)            # the state columns drawn for
  copied = sampled if copy_draws else 0
  carry_state = carries_state(carry_state, x0.shape[-1], sc)
  slots = _slots(h, groups, c, layers, stagger, copied, sc) if slots is None else slots
  most = max(2, min(MAX_SLOTS, c))
  if not 2 <= slots <= most:
    raise ValueError(f"the fp8 roll-out takes 2 to {most} ring slots here, got {slots}")
  need = _shared_bytes(h, groups, slots, layers, stagger, copied, sc)
  if need > _SHARED_MEMORY_BYTES:
    raise ValueError(f"the fp8 roll-out needs {need // 1024} KiB of shared memory at "
                     f"{block_rows} rows and {slots} ring slots (at most "
                     f"{_SHARED_MEMORY_BYTES // 1024}); use fewer slots or block_rows=64")
  horizon, s = actions.shape[1], x0.shape[-1]
  trace = None
  if trace_dir is not None and not interpret:
    trace = trace_option(trace_dir, trace_events(h, groups, slots, layers, stagger, copied, sc),
                         trace_regions_per_step(h, layers), horizon, block_rows, slots)
  repeats = 1
  if actions.shape[0] not in (1, k) or (actions.shape[0] != k and not candidates):
    raise ValueError(f"the fp8 roll-out takes actions [K, H, R, A] for K = {k} members, or "
                     f"[1, H, N, A] shared by all in the candidate layout; got {actions.shape}")
  if candidates:                        # x0 [K, N, Q, S], actions [K or 1, H, N, A]
    n, repeats = x0.shape[1], x0.shape[2]
    if actions.shape[2] != n:
      raise ValueError(f"the candidate layout takes x0 [K, N, Q, S] and actions [K, H, N, A] "
                       f"for the same N; got {x0.shape} and {actions.shape}")
    if not candidate_layout_fits(repeats, block_rows):
      raise ValueError(f"the candidate layout takes Q rows a candidate where Q is a power of "
                       f"two and {block_rows} / Q a multiple of 8; got Q {repeats}")
    x0 = to_candidate_rows(x0, block_rows)
    r, rp = n * repeats, x0.shape[1]    # the rows drawn for; the kernel's rows
    action_rows = rp // repeats
  else:
    r = actions.shape[2]
    rp = action_rows = _round_up(r, block_rows)
  x = jnp.zeros((k, rp, sc), jnp.float32).at[:, :x0.shape[1], :s].set(x0)
  norm = packed.action_norm[:actions.shape[0]]   # pack's one normaliser on every member
  acts = action_operand(actions, norm[:, 0], norm[:, 1], action_rows)
  words = jnp.broadcast_to(seeds[:, :, None], (k, 2, sc))
  live = None
  if live_hidden is not None:
    if not 1 <= live_hidden <= h:
      raise ValueError(f"live_hidden must be in [1, {h}] (the padded hidden width), got "
                       f"{live_hidden}")
    live = min(_round_up(live_hidden, 8), h)
  bias = packed.bias * HALF if halved_bias else packed.bias
  out = _batchable(groups, slots, layers, swish, sampled, r, interpret, stagger, trace,
                   bool(halved_bias), bool(clip), bool(pingpong), bool(copy_draws), swizzle,
                   bool(carry_state), bool(early_draws), repeats, bool(paired_draws), live,
                   min(_round_up(s, 8), sampled) if narrow_sample else None)(
      packed.ring, packed.first, packed.action, packed.consts, bias, x, acts, words)
  if candidates:
    return from_candidate_rows(out[..., :s], r // repeats, repeats, block_rows)
  return out[:, :, :r, :s]
