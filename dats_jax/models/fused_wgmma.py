"""The ensemble's forward pass as a Hopper warp-group MMA kernel (Pallas, Mosaic GPU backend).

The Triton kernels of :mod:`dats_jax.models.fused` run the planner at about 70 TFLOP/s of an
H100's ~800 (benchmarks/README.md). This one is written for Hopper's tensor-core path
directly: each kernel instance takes 64 or 128 rows of one member, keeps their activations in
shared memory, and streams that member's weights from L2 through a ring of 64-row chunks with
TMA copies, so the next chunk loads while ``wgmma`` multiplies the current one. Biases ride
on the tensor cores too, split into a bf16 high and low part (about 16 bits of the float32
bias): where the padding to 64 leaves two spare input columns and two spare hidden units (the
paper's 200 units, up to 62 inputs) they sit in the weight ring itself, in the rows that meet
columns holding 1.0 (as :mod:`dats_jax.models.wgmma_rollout` does), which leaves room for a
third ring slot at 128 rows; otherwise every layer starts with a K = 16 product of a ones
block with them. Each layer then accumulates its chunks in float32.

Each instance is warp-specialised: one or two compute warp groups of 64 rows each, and one
more that only issues the copies. With two, both multiply every weight chunk the producer
loads once, halving the weight traffic per row.

Operands are bf16 with float32 accumulation, as ``--planner-dtype bfloat16`` elsewhere; hidden
sizes are padded to one multiple of 64 (at most 256), inputs to a multiple of 64, outputs to 64.
Off a GPU the kernel runs in Pallas's Mosaic GPU interpreter (tests; slow), which simulates
the shared memory, the TMA copies and the barriers.

Letters: K members, R rows, I inputs, H hidden units, S outputs (targets), L hidden-to-hidden
layers, C weight chunks of 64 rows.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from dats_jax.models.ensemble import bound_logvar, layer_names
from dats_jax.models.fused import fold_normalizer

BLOCK_ROWS = 64      # rows per kernel instance: one warp group's wgmma M
CHUNK = 64           # weight rows per ring slot (the 128-byte swizzle of bf16)
BIAS_ROWS = 16       # K of the bias product (rows 0, 1: high and low bf16 parts)
MAX_HIDDEN = 256     # wgmma's largest N; the float32 accumulator is 128 registers a thread
ONES = 2             # spare columns that carry 1.0 into the next layer (bias high, low)
HALF = 0.5           # the packed hidden layers' scale: accumulators hold h / 2 (SWISH)
_SHARED_MEMORY_BYTES = 227 * 1024


class WGMMAPacked(NamedTuple):
  """Planning-ready weights of K members for :func:`forward` (padded sizes primed).

  With the biases folded (``pack``'s default where the padding leaves room) they ride in the
  ring: the inputs' last two padded columns and two spare hidden units of every layer hold 1.0,
  and the weight rows that meet them hold each bias's bf16 high and low parts, so a layer is
  its ring chunks alone; ``bias`` and ``out_bias`` then have no rows (the shapes below with 16
  replaced by 0 and, for ``bias``, (L + 1) * 16 by L + 1: only the layer count is kept).
  """

  ring: jax.Array        # [K, C, 64, H'] bf16: layer 0's kernel, each hidden layer's, in 64-row
                         # chunks; last, the output kernel's 64-row pieces side by side
  bias: jax.Array        # [K, (L + 1) * 16, H'] bf16: per layer rows 0, 1 = high, low parts
  out_bias: jax.Array    # [K, 16, 64] bf16
  max_logvar: jax.Array  # [K, 1, S]
  min_logvar: jax.Array  # [K, 1, S]


def _round_up(n: int, m: int) -> int:
  return -(-int(n) // m) * m


def _pad(x: jax.Array, sizes) -> jax.Array:
  return jnp.pad(x, [(0, s - d) for d, s in zip(x.shape, sizes)])


def _unit_preactivation() -> float:
  """c with swish(c) = c / (1 + exp(-c)) = 1 (Newton's method from 1.3)."""
  c = 1.3
  for _ in range(20):
    s = 1.0 / (1.0 + math.exp(-c))
    c -= (c * s - 1.0) / (s + c * s * (1.0 - s))
  return c


UNIT = _unit_preactivation()   # about 1.27846


def _hi_lo(x: jax.Array) -> tuple[jax.Array, jax.Array]:
  hi = x.astype(jnp.bfloat16).astype(jnp.float32)
  return hi, (x - hi).astype(jnp.bfloat16).astype(jnp.float32)


def _split_bias(b: jax.Array) -> jax.Array:
  """[K, N] float32 -> [K, 16, N] bf16 with rows 0 and 1 the high and low parts."""
  hi, lo = _hi_lo(b)
  rest = jnp.zeros((b.shape[0], BIAS_ROWS - 2, b.shape[1]), jnp.float32)
  return jnp.concatenate([hi[:, None], lo[:, None], rest], axis=1).astype(jnp.bfloat16)


def _with_bias(w: jax.Array, b: jax.Array, rows: int, cols: int, bias_row: int,
               unit: bool) -> jax.Array:
  """[K, rows, cols] float32: w [K, I, O] at the top left, bias b [K, O] as its high and low
  parts in rows bias_row, bias_row + 1; with ``unit`` the last two columns are made 1.0 after
  swish (their pre-activation is UNIT, from the same two rows)."""
  k, i, o = w.shape
  hi, lo = _hi_lo(b)
  m = jnp.zeros((k, rows, cols), jnp.float32).at[:, :i, :o].set(w)
  m = m.at[:, bias_row, :o].set(hi).at[:, bias_row + 1, :o].set(lo)
  if unit:
    u_hi, u_lo = _hi_lo(jnp.float32(UNIT))
    m = m.at[:, bias_row, cols - ONES:].set(u_hi).at[:, bias_row + 1, cols - ONES:].set(u_lo)
  return m


def _side_by_side(m: jax.Array) -> jax.Array:
  """[K, H', 64] -> [K, 1, 64, H']: piece j (rows 64j...) becomes columns 64j..."""
  k, h, o = m.shape
  return jnp.moveaxis(m.reshape(k, h // CHUNK, CHUNK, o), 1, 2).reshape(k, 1, CHUNK, h)


def pack(params, normalizer, fold_biases: bool | None = None) -> WGMMAPacked:
  """Packs EnsembleMLP parameters (leading axis K) and the input normaliser for :func:`forward`.

  ``fold_biases``: put the biases in the ring (:class:`WGMMAPacked`), which drops each layer's
  bias product and its 34 KiB of shared memory (at 128 rows a third ring slot fits), or keep
  them apart (False); None (the default) folds them where the padding leaves two spare input
  columns and two spare hidden units (at most 62 inputs and 62 modulo 64 hidden units, e.g.
  200), and True raises ValueError where it does not.

  Raises ValueError when a hidden layer is wider than 256 or the outputs exceed 64 columns.
  """
  names = layer_names(sum(1 for n in params if n.startswith("layer_")))
  kernels = [params[n]["kernel"] for n in names]                  # [K, I, O]
  biases = [params[n]["bias"][:, 0, :] for n in names]            # [K, O]
  kernels[0], b0 = fold_normalizer(kernels[0], params[names[0]]["bias"], normalizer)
  biases[0] = b0[:, 0, :]
  k, n_in, _ = kernels[0].shape
  widest = max(w.shape[2] for w in kernels[:-1])
  h = _round_up(widest, CHUNK)
  o = _round_up(kernels[-1].shape[2], CHUNK)
  if h > MAX_HIDDEN:
    raise ValueError(f"kernel 'wgmma' takes hidden layers of at most {MAX_HIDDEN} units, got "
                     f"{widest}; use 'fused-split'")
  if o > CHUNK:
    raise ValueError(f"kernel 'wgmma' takes at most {CHUNK // 2} targets (2 x targets "
                     f"outputs), got {kernels[-1].shape[2] // 2}; use 'fused-split'")
  i = _round_up(n_in, CHUNK)
  room = h - widest >= ONES and i - n_in >= ONES
  if fold_biases and not room:
    raise ValueError(f"folding the biases needs {ONES} spare input columns and hidden units "
                     f"in the padding to 64; got {n_in} inputs and {widest} hidden units")
  stats = params["max_logvar"], params["min_logvar"]
  # the hidden layers (and their biases) at half scale: the kernel's accumulators hold h / 2,
  # which its swish takes as is (exact in bf16 and float32: the same outputs)
  if room and fold_biases is not False:
    chunks = [HALF * _with_bias(kernels[0], biases[0], i, h, i - ONES, True)]
    chunks += [HALF * _with_bias(w, b, h, h, h - ONES, True) for w, b in zip(kernels[1:-1],
                                                                               biases[1:-1])]
    ring = jnp.concatenate(chunks, axis=1).reshape(k, -1, CHUNK, h)
    out = _side_by_side(_with_bias(kernels[-1], biases[-1], h, CHUNK, h - ONES, False))
    ring = jnp.concatenate([ring, out], axis=1).astype(jnp.bfloat16)
    empty = lambda *shape: jnp.zeros((k, *shape), jnp.bfloat16)  # noqa: E731
    return WGMMAPacked(ring, empty(len(names) - 1, 0), empty(0, CHUNK), *stats)
  ring = [_pad(kernels[0], (k, i, h))] + [_pad(w, (k, h, h)) for w in kernels[1:-1]]
  ring = HALF * jnp.concatenate(ring, axis=1).reshape(k, -1, CHUNK, h)
  out = _side_by_side(_pad(kernels[-1], (k, h, CHUNK)))
  ring = jnp.concatenate([ring, out], axis=1).astype(jnp.bfloat16)
  bias = jnp.concatenate([_split_bias(_pad(HALF * b, (k, h))) for b in biases[:-1]], axis=1)
  return WGMMAPacked(ring, bias, _split_bias(_pad(biases[-1], (k, CHUNK))), *stats)


def _transforms(minor: int):
  """Tiling and swizzle of a bf16 shared-memory operand whose minor tile has ``minor`` units."""
  swizzle = plgpu.find_swizzle(minor * 16)
  return (plgpu.TilingTransform((8, swizzle // 2)), plgpu.SwizzleTransform(swizzle))


def _swish(h):
  return h / (1.0 + jnp.exp(-h))


# The kernels' swish forms take t = h / 2: both packs hold the hidden layers at half scale
# (HALF; exact in bf16 and float32), so the accumulators hold t and "tanh" needs no multiply.

def _swish_exact(t):
  """swish(2t) exactly as :func:`_swish` computes swish(h) for h = 2t (doubling is exact)."""
  return _swish(2.0 * t)


def _swish_tanh(t):
  """swish(2t) = t + t tanh(t) (the same function): under Mosaic GPU's approx_math one
  tanh.approx.f32 and one FMA an element instead of an ex2.approx and an IEEE division."""
  return t + t * jnp.tanh(t)


def packed_swish_emulated(t, dtype=jnp.bfloat16):
  """What :func:`packed_swish` computes, in XLA ops (the interpreter's path): t rounded to
  ``dtype``, tanh(t) rounded to it, t tanh(t) + t rounded once."""
  t = t.astype(dtype).astype(jnp.float32)
  th = jnp.tanh(t).astype(dtype).astype(jnp.float32)
  return (t * th + t).astype(dtype)


def packed_swish(t, dtype=jnp.bfloat16):
  """swish(2t) = t + t tanh(t) on packed 16-bit pairs (Mosaic GPU only): t rounded to
  ``dtype`` (bfloat16 or float16), then tanh.approx and fma.rn on pairs (bf16x2 or f16x2),
  one instruction per two elements each, where "tanh" takes a tanh.approx.f32 and a float32
  FMA per element and rounds at the end. t: a WGMMA-layout float32 value [64, N] -> ``dtype``
  [64, N]."""
  from jax.experimental.mosaic.gpu import fragmented_array as fa
  from jax._src.lib.mlir import ir
  name = {jnp.dtype(jnp.bfloat16): "bf16", jnp.dtype(jnp.float16): "f16"}[jnp.dtype(dtype)]
  packed = fa.FragmentedArray._lift_fast_packed_instr
  tanh = packed(f"tanh.approx.{name}x2", f"tanh.approx.{name}")
  fma = packed(f"fma.rn.{name}x2", f"fma.rn.{name}")
  layout = plgpu.Layout.WGMMA

  @plgpu.inline_mgpu(arg_types=(layout,), return_type=plgpu.ShapeDtypeStruct(
      t.shape, dtype, layout=layout))
  def run(_, t):
    t = t.astype(ir.BF16Type.get() if name == "bf16" else ir.F16Type.get())
    return t._pointwise(fma, t._pointwise(tanh), t)   # t * tanh(t) + t

  return run(t)


def _swish_bf16(t):
  """swish(2t) on packed bf16 pairs ("tanh-bf16"; :func:`packed_swish`)."""
  return packed_swish(t, jnp.bfloat16)


SWISH = {"exact": _swish_exact, "tanh": _swish_tanh, "tanh-bf16": _swish_bf16}


def swish_function(swish: str, interpret: bool):
  """The activation for a swish option name, a function of t = h / 2 (the packed layers' half
  scale) returning swish(h); off the GPU "tanh-bf16" is emulated in XLA ops."""
  if interpret and swish == "tanh-bf16":
    return packed_swish_emulated
  return SWISH[swish]


def store_activations(dst, out, swish: str, piecewise: bool, interpret: bool = False):
  """dst[...] = swish(2 out) in bf16 (a shared-memory ref and an accumulator's value [64, H'],
  half the pre-activations: :func:`swish_function`); with ``piecewise`` 64 columns at a time,
  so fewer results are live beside ``out``."""
  fn = swish_function(swish, interpret)
  if not piecewise:
    dst[...] = fn(out).astype(jnp.bfloat16)
    return
  for j in range(0, out.shape[1], CHUNK):      # the last piece shorter at a narrow H'
    width = min(CHUNK, out.shape[1] - j)
    dst.at[:, pl.ds(j, width)][...] = fn(out[:, j:j + width]).astype(jnp.bfloat16)


def ring_products(acc, chunks, ring_s, ready, consumed, overlap: bool, tail=None, *,
                  after=None, pending=None, drain: bool = True):
  """Multiply-accumulates weight-ring chunks into ``acc`` (inside a compute warp group).

  ``chunks`` lists (slot, pieces): pieces(ring_s.at[slot]) gives the (A, B) operand pairs of
  the chunk in that slot, or (accumulator, A, B) triples to multiply into another accumulator
  than ``acc``. Each chunk waits for ``ready[slot]``; its slot is released with
  ``consumed[slot]`` once its MMAs have finished: before the next chunk's wait, or with
  ``overlap`` after the next chunk's MMAs are issued (``wgmma_wait(n)``: at most the n groups
  just issued still run), so one chunk's MMAs overlap the next chunk's wait. ``tail()``, if
  given, runs once the last chunk's MMAs are issued, before they are awaited: with ``overlap``
  the last two chunks' MMAs may still run then (one group each), so it may work on
  accumulators and shared memory that those two do not touch. ``after`` maps a chunk's index
  to a function run right after that chunk's MMAs are issued, before they are awaited (so
  with ``overlap`` that chunk's and the one before's may still run).

  ``pending``: slots of an earlier call whose MMAs may still run (released here, once the
  first chunk's wait has seen them finish). With ``drain=False`` the last MMAs are not
  awaited: the slots whose MMAs may still run are returned, for the next call's ``pending``.
  """
  pending = list(pending or [])           # slots whose MMAs may still run, oldest first
  for n, (s, pieces) in enumerate(chunks):
    with jax.named_scope("chunk_wait"):   # the kernel trace's regions (see trace_dir)
      plgpu.barrier_wait(ready.at[s])
    ops = pieces(ring_s.at[s])
    for op in ops:
      plgpu.wgmma(*(op if len(op) == 3 else (acc, *op)))
    if after and n in after:
      after[n]()
    if not overlap:
      with jax.named_scope("mma_wait"):
        plgpu.wgmma_wait(0)
      for p in pending:
        plgpu.barrier_arrive(consumed.at[p])
      pending = []
      plgpu.barrier_arrive(consumed.at[s])
      continue
    if pending and not (tail is not None and n == len(chunks) - 1):
      with jax.named_scope("mma_wait"):
        plgpu.wgmma_wait(len(ops))
      for p in pending:                   # all but this chunk's MMAs have finished
        plgpu.barrier_arrive(consumed.at[p])
      pending = []
    pending.append(s)
  if tail is not None:
    tail()
  if not drain:
    return pending
  if pending:
    with jax.named_scope("mma_drain"):
      plgpu.wgmma_wait(0)
    for s in pending:
      plgpu.barrier_arrive(consumed.at[s])
  return []


def _layout(packed: WGMMAPacked):
  """Static sizes (I', H', L, C) and whether the biases are folded, read off the shapes."""
  _, c, _, h = packed.ring.shape
  folded = packed.bias.shape[-1] == 0
  layers = packed.bias.shape[1] // (1 if folded else BIAS_ROWS) - 1
  i = (c - 1 - layers * h // CHUNK) * CHUNK
  return i, h, layers, c, folded


def output_columns(targets: int) -> int:
  """Float32 output columns staged per row for ``targets`` S (mean and log-variance, 2S):
  16 where they fit (pendulum, cartpole), which at 128 rows leaves room for a fourth ring slot
  with folded biases, else all 64 of the output product."""
  return 16 if 2 * targets <= 16 else CHUNK


def _shared_bytes(i: int, h: int, layers: int, groups: int, slots: int,
                  folded: bool = False, out_cols: int = CHUNK) -> int:
  """Shared memory of one instance: inputs, activations, ring, outputs (``out_cols`` float32
  columns); unless the biases are folded, the biases and the two ones blocks of their
  products."""
  rows = groups * BLOCK_ROWS
  biases = 0 if folded else ((layers + 1) * BIAS_ROWS * h + BIAS_ROWS * CHUNK
                             + BLOCK_ROWS * BIAS_ROWS)
  return 2 * (rows * (i + h) + slots * CHUNK * h + biases) + 4 * rows * out_cols


def _slots(i: int, h: int, layers: int, groups: int, folded: bool = False,
           out_cols: int = CHUNK) -> int:
  """The most ring slots (at most 4) that fit shared memory; ValueError if not even 2."""
  for slots in (4, 3, 2):
    if _shared_bytes(i, h, layers, groups, slots, folded, out_cols) <= _SHARED_MEMORY_BYTES:
      return slots
  raise ValueError(f"the packed ensemble needs "
                   f"{_shared_bytes(i, h, layers, groups, 2, folded, out_cols) // 1024} KiB "
                   f"of shared memory at {groups * BLOCK_ROWS} rows per instance (at most "
                   f"{_SHARED_MEMORY_BYTES // 1024}); use block_rows=64 or 'fused-split'")


def ring_slots(packed: WGMMAPacked, block_rows: int = 128) -> int:
  """The ring slots :func:`forward` uses by default for ``packed`` at ``block_rows``."""
  i, h, layers, _, folded = _layout(packed)
  return _slots(i, h, layers, block_rows // BLOCK_ROWS, folded,
                output_columns(packed.max_logvar.shape[-1]))


def _interpret_params():
  params = getattr(plgpu, "InterpretGPUParams", None)
  if params is None:   # jax 0.10 keeps it private
    from jax._src.pallas.mosaic_gpu.interpret.params import InterpretGPUParams as params
  return params()


def _kernel_call(ring, biases, x, *, layers: int, x_group: int, groups: int, slots: int,
                 out_cols: int, swish: str, overlap: bool, piecewise: bool, interpret: bool):
  """The pallas kernel on K members: x [K / x_group, R', I'] bf16 -> [K, R', out_cols] float32
  (the first ``out_cols`` columns of the output product), through ``slots`` ring slots.

  Warp-specialised: ``groups`` compute warp groups take 64 rows each; one more issues the TMA
  copies, refilling a ring slot once every compute group has arrived on its "consumed"
  barrier. ``biases``: (bias, out_bias, ones) for a bias product ahead of each layer's
  chunks, or () when they are folded into the ring (each accumulator then starts at zero).
  With ``piecewise`` each layer's activations are computed and stored 64 columns at a time (a
  lower peak register count beside the 128-register accumulator).
  """
  k, c, _, h = ring.shape
  _, r, i = x.shape
  block = groups * BLOCK_ROWS
  folded = not biases
  n0 = i // CHUNK
  owner = [0] * n0 + [n for n in range(1, layers + 1) for _ in range(h // CHUNK)] + [layers + 1]
  bf = jnp.bfloat16

  def body(ring_g, x_g, *rest):
    *bias_g, out_g = rest             # (bias, out_bias, ones) in global memory, or ()
    member, row_block = lax.axis_index("k"), lax.axis_index("r")
    wg = lax.axis_index("wg")

    def scoped(x_s, h_s, ring_s, out_s, loaded, ready, consumed, *bias_s):
      @pl.when(wg == groups)
      def _memory():
        if groups > 1:
          plgpu.set_max_registers(40, action="decrease")
        rows = pl.ds(row_block * block, block)
        srcs = [x_g.at[member // x_group, rows]]
        if not folded:
          srcs += [bias_g[0].at[member], bias_g[1].at[member], bias_g[2]]
        for src, dst in zip(srcs, (x_s, *bias_s)):
          plgpu.copy_gmem_to_smem(src, dst, loaded.at[0])
        for f in range(c):
          if f >= slots:       # every compute group is done with the slot's last chunk
            plgpu.barrier_wait(consumed.at[f % slots])
          plgpu.copy_gmem_to_smem(ring_g.at[member, f], ring_s.at[f % slots],
                                  ready.at[f % slots])
        for f in range(max(c, slots), c + slots):   # the last round: every phase observed
          plgpu.barrier_wait(consumed.at[f % slots])

      @pl.when(wg < groups)
      def _compute():
        if groups > 1:
          plgpu.set_max_registers(232, action="increase")
        mine = pl.ds(wg * BLOCK_ROWS, BLOCK_ROWS)
        plgpu.barrier_wait(loaded.at[0])

        def product(n, width, pieces):
          """Layer n: its bias (unless folded), then the ring chunks it owns; pieces(j, slot)
          -> the (A, B) operand pairs of its j-th chunk."""
          def run(acc):
            if not folded:
              bias_rows, out_bias_rows, ones_rows = bias_s
              plgpu.wgmma(acc, ones_rows, (bias_rows.at[pl.ds(n * BIAS_ROWS, BIAS_ROWS)]
                                           if n <= layers else out_bias_rows))
            ring_products(acc, [(f % slots, functools.partial(pieces, j)) for j, f in
                                enumerate(f for f in range(c) if owner[f] == n)],
                          ring_s, ready, consumed, overlap)
            return acc[...]
          return pl.run_scoped(run, plgpu.ACC((BLOCK_ROWS, width), jnp.float32))

        cols = lambda j: pl.ds(j * CHUNK, CHUNK)
        src = x_s.at[mine]
        for n in range(layers + 1):
          out = product(n, h, lambda j, w, src=src: [(src.at[:, cols(j)], w)])
          store_activations(h_s.at[mine], out, swish, piecewise, interpret)
          plgpu.commit_smem()
          src = h_s.at[mine]
        # The output kernel is one ring chunk: W_out's 64-row pieces side by side.
        out = product(layers + 1, CHUNK, lambda j, w: [
            (src.at[:, cols(m)], w.at[:, cols(m)]) for m in range(h // CHUNK)])
        out_s.at[mine][...] = out if out_cols == CHUNK else out[:, :out_cols]
        plgpu.commit_smem()
        plgpu.copy_smem_to_gmem(out_s.at[mine],
                                out_g.at[member, pl.ds(row_block * block + wg * BLOCK_ROWS,
                                                       BLOCK_ROWS)])
        plgpu.wait_smem_to_gmem(0)

    bias_scratch = () if folded else (
        plgpu.SMEM(((layers + 1) * BIAS_ROWS, h), bf, transforms=_transforms(BIAS_ROWS)),
        plgpu.SMEM((BIAS_ROWS, CHUNK), bf, transforms=_transforms(BIAS_ROWS)),
        plgpu.SMEM((BLOCK_ROWS, BIAS_ROWS), bf, transforms=_transforms(BIAS_ROWS)))
    pl.run_scoped(
        scoped,
        plgpu.SMEM((block, i), bf, transforms=_transforms(CHUNK)),
        plgpu.SMEM((block, h), bf, transforms=_transforms(CHUNK)),
        plgpu.SMEM((slots, CHUNK, h), bf, transforms=_transforms(CHUNK)),
        plgpu.SMEM((block, out_cols), jnp.float32),
        plgpu.Barrier(num_arrivals=1 + len(bias_scratch), num_barriers=1),
        plgpu.Barrier(num_arrivals=1, num_barriers=slots),
        plgpu.Barrier(num_arrivals=groups, num_barriers=slots),
        *bias_scratch,
        collective_axes="wg",
    )

  return plgpu.kernel(
      body, out_type=jax.ShapeDtypeStruct((k, r, out_cols), jnp.float32),
      grid=(k, r // block), grid_names=("k", "r"), num_threads=groups + 1, thread_name="wg",
      compiler_params=plgpu.CompilerParams(approx_math=True),
      interpret=_interpret_params() if interpret else None,
  )(ring, x, *biases)


@functools.lru_cache(maxsize=None)
def _batchable(group: int, groups: int, layers: int, folded: bool, slots: int, out_cols: int,
               swish: str, overlap: bool, piecewise: bool, interpret: bool):
  """The kernel on K members for x [K / group, R', I'] (member k reads x[k // group]), with a
  batching rule that folds vmapped axes (seeds) into the member axis: a vmapped planner still
  makes one kernel launch, and nested vmaps fold in turn. Its arguments: (ring, x) with the
  biases folded, else (ring, x, bias, out_bias)."""

  def call(ring, x, *bias):
    ones = () if folded else (
        jnp.zeros((BLOCK_ROWS, BIAS_ROWS), jnp.bfloat16).at[:, :2].set(1),)
    return _kernel_call(ring, (*bias, *ones), x, layers=layers, x_group=group, groups=groups,
                        slots=slots, out_cols=out_cols, swish=swish, overlap=overlap,
                        piecewise=piecewise, interpret=interpret)
  return fold_vmap_into_members(call)


def fold_vmap_into_members(fn):
  """``fn`` (arrays with a leading member axis -> one array with it) with a batching rule that
  folds a vmapped axis into the member axis: [B, K, ...] -> [B * K, ...], then back. A vmapped
  planner so still makes one kernel launch per call, and nested vmaps fold in turn."""
  call = jax.custom_batching.custom_vmap(fn)

  @call.def_vmap
  def _batched(axis_size, in_batched, *args):
    def merge(a, batched):
      a = a if batched else jnp.broadcast_to(a, (axis_size,) + a.shape)
      return a.reshape((axis_size * a.shape[1],) + a.shape[2:])
    out = call(*(merge(a, b) for a, b in zip(args, in_batched)))
    return out.reshape((axis_size, -1) + out.shape[1:]), True

  return call


@functools.partial(jax.jit, static_argnames=("block_rows", "swish", "overlap", "piecewise",
                                             "slots", "interpret"))
def forward(packed: WGMMAPacked, x: jax.Array, block_rows: int = 128, swish: str = "tanh",
            overlap: bool = True, piecewise: bool = False, slots: int | None = None,
            interpret: bool | None = None):
  """Every member's Gaussian for its rows: (mean, logvar), each [K, R, S].

  Args:
    packed: from :func:`pack`.
    x: [K, R, I] (member k gets x[k]) or [R, I] (every member gets the same rows); raw,
      un-normalised inputs.
    block_rows: rows per kernel instance, 64 (one compute warp group) or 128 (two, sharing
      each weight chunk: half the weight traffic).
    swish: "tanh" (h/2 + h/2 tanh(h/2), one approximate tanh an element on the GPU; the
      default), "exact" (h / (1 + exp(-h))) or "tanh-bf16" (the same on packed bf16 pairs,
      rounded to bf16 inside; experimental; emulated in XLA ops by the interpreter).
    overlap: issue each weight chunk's MMAs before the previous chunk's have finished (its
      ring slot is then released one chunk later; the default) or wait for them.
    piecewise: compute and store each layer's activations 64 columns at a time instead of all
      at once (experimental).
    slots: weight-ring slots, from 2 to :func:`ring_slots` (the default: the most that fit
      shared memory, at most 4).
    interpret: run in the Mosaic GPU interpreter; default: when the backend is not a GPU.
  """
  if block_rows not in (BLOCK_ROWS, 2 * BLOCK_ROWS):
    raise ValueError(f"kernel 'wgmma' takes block_rows 64 or 128, got {block_rows}")
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  i, h, layers, _, folded = _layout(packed)
  groups = block_rows // BLOCK_ROWS
  most = ring_slots(packed, block_rows)   # fails early, with the sizes, if shared memory is short
  if slots is not None and not 2 <= slots <= most:
    raise ValueError(f"kernel 'wgmma' takes 2 to {most} ring slots here, got {slots}")
  s = packed.max_logvar.shape[-1]
  r = x.shape[-2]
  x = _pad(x, x.shape[:-2] + (_round_up(r, block_rows), i))
  if folded:                             # the inputs' last columns carry 1.0 into the biases
    x = x.at[..., i - ONES:].set(1.0)
  x = x.astype(jnp.bfloat16)
  k = packed.ring.shape[0]
  if swish not in SWISH:
    raise ValueError(f"kernel 'wgmma' computes swish as one of {sorted(SWISH)}, got {swish!r}")
  call = _batchable(k if x.ndim == 2 else 1, groups, layers, folded, slots or most,
                    output_columns(s), swish, bool(overlap), bool(piecewise), interpret)
  biases = () if folded else (packed.bias, packed.out_bias)
  out = call(packed.ring, x[None] if x.ndim == 2 else x, *biases)
  mean, raw = out[:, :r, :s], out[:, :r, s:2 * s]
  return mean, bound_logvar(raw, packed.max_logvar, packed.min_logvar)
