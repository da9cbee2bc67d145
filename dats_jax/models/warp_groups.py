"""What the two whole-horizon kernels share: their grid, the compute warp groups' turns, each
step's draws, the loop over steps, and the trace's room.

:mod:`dats_jax.models.wgmma_rollout` (bf16) and :mod:`dats_jax.models.fp8_rollout` (fp8) are
both warp-specialised Mosaic GPU kernels: one or two compute warp groups of 64 rows each and one
copy warp group streaming a step's weight chunks through a ring of shared-memory slots, all H
steps in one launch. The pieces here take the kernels' refs and sizes as arguments and hold no
layout of their own.

Letters: K members, R rows, H horizon steps, C weight chunks a step.
"""

from __future__ import annotations

import functools
import math

import numpy as np

import jax
import jax.numpy as jnp
from jax import lax
from jax.experimental import pallas as pl
from jax.experimental.pallas import mosaic_gpu as plgpu

from dats_jax.models.fused_wgmma import BLOCK_ROWS, _SHARED_MEMORY_BYTES, _interpret_params
from dats_jax.models.hashed_noise import (STATE_COLUMNS, counters, hashed_normal,
                                         hashed_normal_pair)

STATES = STATE_COLUMNS  # the states' padded columns by default (64)


def noise_scale(raw, exp_neg_max, exp_min):
  """exp(logvar / 2) for the ensemble's softly bounded log-variance, logvar = min +
  softplus(max - softplus(max - raw) - min) (:mod:`dats_jax.models.ensemble`), from
  exp(-max) and exp(min): that is var = exp(min) + 1 / (exp(-max) + exp(-raw)), an exp, a
  reciprocal and a reciprocal square root an element (std = var rsqrt(var): Mosaic GPU
  lowers no sqrt) where the two softplus and the exp take five transcendentals. Overflow is
  benign: exp(-raw) = inf gives var = exp(min) > 0."""
  var = exp_min + 1.0 / (exp_neg_max + jnp.exp(-raw))
  return var * lax.rsqrt(var)


def row_constant(load, ref, n: int, layout, width: int = STATES):
  """Row n of the shared-memory buffer ``ref`` (of 64 columns, or 32) on each of a warp
  group's 64 rows, its first ``width`` columns: ``load(ref, n, layout.reduce(0))``
  broadcast."""
  cols = ref.shape[-1]
  v = lax.broadcast_in_dim(load(ref, n, layout.reduce(0)), (BLOCK_ROWS, cols), (1,))
  return v if width == cols else v[:, :width]


def concat_columns(a, b, interpret: bool):
  """[64, W1] and [64, W2] -> [64, W1 + W2] of one float dtype (on the GPU two WGMMA-layout
  arrays whose widths are multiples of 8, joined by their registers: no data moves)."""
  if a.dtype != b.dtype:
    raise ValueError(f"concat_columns joins arrays of one dtype, got {a.dtype} and {b.dtype}")
  if interpret:
    return jnp.concatenate([a, b], axis=1)
  from jax.experimental.mosaic.gpu import fragmented_array as fa
  layout = plgpu.Layout.WGMMA

  @plgpu.inline_mgpu(arg_types=(layout, layout), return_type=plgpu.ShapeDtypeStruct(
      (a.shape[0], a.shape[1] + b.shape[1]), a.dtype, layout=layout))
  def run(_, a, b):                # registers [row tiles, column tiles of 8, ...]
    return fa.FragmentedArray(_registers=np.concatenate([a.registers, b.registers], axis=1),
                              _layout=a.layout, _is_signed=None)
  return run(a, b)


def warp_group_draws(t, rows: int, first_row, seeds_s, load, layout, sampled: int,
                     interpret: bool, row_of=None, paired: bool = False):
  """Step t's noise [64, sampled] for a warp group's 64 rows from ``first_row`` on, of a
  member's ``rows`` (:func:`hashed_noise.kernel_noise`), from the seed words in ``seeds_s``
  [2, 64] (each word on every column). ``row_of``: maps the warp group's row offsets [64,
  sampled] (0 to 63, int32) to the rows whose draws they take (default: ``first_row`` on).
  ``paired``: half the hashes, each giving a cosine and a sine (``kernel_noise``'s
  ``paired=sampled``; sampled a multiple of 16)."""
  width = sampled // 2 if paired else sampled

  def iota(dim):
    v = lax.broadcasted_iota(jnp.int32, (BLOCK_ROWS, width), dim)
    return v if interpret else plgpu.layout_cast(v, layout)
  row = iota(0) + first_row if row_of is None else row_of(iota(0))
  args = (counters(t, rows, row, iota(1)), row_constant(load, seeds_s, 0, layout, width),
          row_constant(load, seeds_s, 1, layout, width))
  if not paired:
    return hashed_normal(*args)
  return concat_columns(*hashed_normal_pair(*args), interpret)


def hand_over_after(chunks: int, slots: int) -> int:
  """The position (from 0) of a product's ring chunk after whose MMAs are issued a compute
  warp group hands the turn over (:func:`mma_turns`): the product's last chunk, or its
  ``slots``-th where it has more. Later chunks reuse slots that only the other warp group can
  free, once it has the turn (handing over after the last of more than ``slots`` chunks
  stalls both: tests/test_models.py plays the ring and the turns out)."""
  return min(chunks, slots) - 1


def mma_turns(turn, wg, on: bool):
  """(wait, hand_over, last) for compute warp groups 0 and 1 taking turns to issue their
  products' MMAs (``pingpong``): warp group 0 a product, then 1 the same, then 0 the next, ...
  A product of more ring chunks than slots must hand over before its chunks wrap round the
  ring (the other warp group frees the slots), else the kernel stalls. ``turn``:
  two barriers of one arrival, warp group w waiting on turn[w]. ``wait(t)`` before a product's
  first MMA (``t``: the step of its first product, which warp group 0 issues at once on step
  0), ``hand_over()`` after its last; ``last()`` once after the loop (warp group 1's last turn,
  which warp group 0 takes, so every phase is observed). No-ops unless ``on``. A trace
  records each wait as the region turn_wait."""
  def wait(t=None):
    if not on:
      return
    if t is None:
      with jax.named_scope("turn_wait"):
        plgpu.barrier_wait(turn.at[wg])
      return

    @pl.when(jnp.logical_or(wg > 0, t > 0))
    def _():
      with jax.named_scope("turn_wait"):
        plgpu.barrier_wait(turn.at[wg])

  def hand_over():
    if on:
      plgpu.barrier_arrive(turn.at[1 - wg])

  def last():
    if on:
      @pl.when(wg == 0)
      def _():
        plgpu.barrier_wait(turn.at[0])
  return wait, hand_over, last


def horizon_kernel(body, k: int, horizon: int, r: int, block: int, groups: int, trace,
                   interpret: bool, columns: int = STATES):
  """The Mosaic GPU kernel of a whole-horizon roll-out ``body`` (:mod:`wgmma_rollout`'s and
  :mod:`fp8_rollout`'s): grid (members K, row blocks of ``block``), ``groups`` compute warp
  groups and the copy one, states [K, H, R', columns] float32 out, approximate math;
  ``trace`` = (directory, events) turns on Mosaic GPU's profiler (:func:`trace_option`)."""
  return plgpu.kernel(
      body, out_type=jax.ShapeDtypeStruct((k, horizon, r, columns), jnp.float32),
      grid=(k, r // block), grid_names=("k", "r"), num_threads=groups + 1, thread_name="wg",
      compiler_params=plgpu.CompilerParams(
          approx_math=True, **({} if trace is None else dict(profile_dir=trace[0],
                                                             profile_space=trace[1]))),
      interpret=_interpret_params() if interpret else None)


def spare_trace_regions(used_bytes: int, groups: int) -> int:
  """How many regions each warp group can record in the shared memory a kernel using
  ``used_bytes`` leaves spare (16 bytes a region, a 12-byte header; 1 KiB kept for
  alignment)."""
  return max(0, ((_SHARED_MEMORY_BYTES - used_bytes - 1024) // (groups + 1) - 12) // 16)


def trace_option(trace_dir: str, space: int, per_step: int, horizon: int, block_rows: int,
                 slots: int) -> tuple[str, int]:
  """A kernel's ``trace`` = (trace_dir, space); ValueError where ``horizon`` steps of up to
  ``per_step`` regions a warp group (and 4 more) do not fit in ``space``."""
  needed = horizon * per_step + 4
  if needed > space:
    raise ValueError(f"a trace of {horizon} steps takes up to {needed} regions a warp group; "
                     f"{space} fit in the spare shared memory at {block_rows} rows and {slots} "
                     f"slots: trace at most {(space - 4) // per_step} steps")
  return trace_dir, space


def steps(step, horizon: int, c: int, slots: int, carry=None):
  """Runs ``carry = step(t, phase, carry)`` for t < horizon in a device loop. Chunk j of step t
  sits in ring slot (t C + j) mod slots; the loop body holds as many steps (phases 0, 1, ...) as
  it takes for that to repeat, slots / gcd(C, slots), so every slot index stays static."""
  period = slots // math.gcd(c, slots)
  carry = lax.fori_loop(0, horizon // period, lambda i, cr: functools.reduce(
      lambda cr, p: step(period * i + p, p, cr), range(period), cr), carry)
  for p in range(horizon % period):     # the rest start at a multiple of the period
    carry = step(horizon - horizon % period + p, p, carry)
  return carry
