"""The ensemble's forward pass as one GPU kernel per call (Pallas, Triton backend), for planning.

Planning evaluates the elite members on a few thousand rows per step, 150 steps per action. XLA
runs a matmul per layer plus separate elementwise kernels for bias and swish, so activations
go to memory and back between layers (profiled on an H200: the GPU is busy, the small matmuls
and the memory-bound elementwise kernels take the time; benchmarks/README.md). Here one kernel
runs every layer of one member on a block of ``block_rows`` rows, the activations never leaving
the chip. Weights are packed once per plan
(:func:`pack`): the input normaliser is folded into the first layer, every size is padded with
zeros to a power of two (Triton's block shapes) -- or, with ``split_hidden``, each hidden size
to a multiple of 16 cut into power-of-two blocks (200 -> 128 + 64 + 16: 1.5x fewer
multiply-adds than 256, and a float32 layer fits shared memory) -- and the kernels are cast to
the compute dtype; products accumulate in float32 and leave as float32. Off a GPU the same
kernel runs in Pallas's interpreter (tests; slow).

The whole-horizon kernels that build on these helpers are in :mod:`dats_jax.models.fused_rollout`.

Letters: K members, R rows, I inputs, H hidden units, S outputs (targets).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from dats_jax.models.ensemble import bound_logvar, layer_names


class PackedEnsemble(NamedTuple):
  """Planning-ready weights of K members (padded sizes marked with a prime).

  Every layer's kernel is a grid of blocks whose sides are powers of two: ``kernels[l][i][j]``
  maps input chunk i to output chunk j, [K, I'_i, O'_j]. With power-of-two padding each layer
  is one block; with ``split_hidden`` a hidden size is padded to a multiple of 16 and cut into
  power-of-two chunks (200 -> 208 = 128 + 64 + 16), so the kernel does 1.5x fewer multiply-adds
  than at 256 at the price of more, smaller products.
  """

  kernels: tuple       # per layer: per input chunk: per output chunk [K, I'_i, O'_j], compute dtype
  biases: tuple        # per layer: per output chunk [K, 1, O'_j] float32
  max_logvar: jax.Array  # [K, 1, S]
  min_logvar: jax.Array  # [K, 1, S]


# Shared memory a Triton block may use on an H100/H200 (227 KiB); one layer's kernel lives there.
_SHARED_MEMORY_BYTES = 227 * 1024


def _pow2(n: int, least: int = 16) -> int:
  return max(least, 1 << (int(n) - 1).bit_length())


def _chunks(n: int, split: bool) -> tuple[int, ...]:
  """Power-of-two block sides (each >= 16, largest first) covering n units."""
  if not split:
    return (_pow2(n),)
  n = -(-int(n) // 16) * 16
  return tuple(1 << b for b in range(n.bit_length() - 1, 3, -1) if n & (1 << b))


def _pad_to(x: jax.Array, axis: int, size: int) -> jax.Array:
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, size - x.shape[axis])
  return jnp.pad(x, widths)


def _offsets(sizes):
  return [sum(sizes[:i]) for i in range(len(sizes))]


def fold_normalizer(w: jax.Array, b: jax.Array, normalizer):
  """Layer 0's kernel [K, I, O] and bias [K, 1, O] with the input normaliser folded in:
  ((x - m) / s) W + b = x (W / s) + (b - (m / s) W)."""
  scale = 1.0 / normalizer.std
  b = b - jnp.einsum("i,kio->ko", normalizer.mean * scale, w,
                     precision=jax.lax.Precision.HIGHEST)[:, None, :]
  return w * scale[None, :, None], b


def pack(params, normalizer, compute_dtype: str = "bfloat16",
         split_hidden: bool = False) -> PackedEnsemble:
  """Packs EnsembleMLP parameters (leading axis K) and the input normaliser for :func:`forward`.

  The normaliser is folded into layer 0: ((x - m) / s) W + b = x (W / s) + (b - (m / s) W).
  The input and output sizes are padded to powers of two; hidden sizes too, or, with
  ``split_hidden``, to multiples of 16 cut into power-of-two chunks.
  """
  names = layer_names(sum(1 for n in params if n.startswith("layer_")))
  kernels, biases = [], []
  for i, name in enumerate(names):
    w, b = params[name]["kernel"], params[name]["bias"]           # [K, I, O], [K, 1, O]
    if i == 0:
      w, b = fold_normalizer(w, b, normalizer)
    rows = _chunks(w.shape[1], split_hidden and i > 0)
    cols = _chunks(w.shape[2], split_hidden and i < len(names) - 1)
    w = _pad_to(_pad_to(w, 1, sum(rows)), 2, sum(cols)).astype(compute_dtype)
    b = _pad_to(b, 2, sum(cols)).astype(jnp.float32)
    kernels.append(tuple(tuple(w[:, r0:r0 + r, c0:c0 + c] for c0, c in zip(_offsets(cols), cols))
                         for r0, r in zip(_offsets(rows), rows)))
    biases.append(tuple(b[:, :, c0:c0 + c] for c0, c in zip(_offsets(cols), cols)))
  return PackedEnsemble(tuple(kernels), tuple(biases), params["max_logvar"],
                        params["min_logvar"])


def _swish(h):
  return h / (1.0 + jnp.exp(-h))


def _mlp_kernel(x_ref, *refs, layout):
  """layout: per layer (input chunks, output chunks); refs: per layer its kernel blocks
  (row-major), then its bias chunks; the output last."""
  o_ref = refs[-1]
  h = [x_ref[...].astype(jnp.float32)]
  p = 0
  for layer, (n_in, n_out) in enumerate(layout):
    w, b = refs[p:p + n_in * n_out], refs[p + n_in * n_out:p + n_in * n_out + n_out]
    p += n_in * n_out + n_out
    out = []
    for j in range(n_out):
      acc = b[j][...]
      for i in range(n_in):
        blk = w[i * n_out + j]
        acc = acc + jnp.dot(h[i].astype(blk.dtype), blk[...], preferred_element_type=jnp.float32)
      if layer < len(layout) - 1:
        acc = _swish(acc)
      out.append(acc)
    h = out
  o_ref[...] = h[0]


def _launch(block_rows: int, num_warps: int, interpret: bool | None):
  """(interpret, Triton compiler params) for a kernel of ``block_rows`` x ``num_warps``."""
  if block_rows < 16 or block_rows & (block_rows - 1):
    raise ValueError(f"block_rows must be a power of two >= 16, got {block_rows}")
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  if interpret:
    return True, None
  from jax.experimental.pallas import triton as plgpu
  return False, plgpu.CompilerParams(num_warps=num_warps, num_stages=1)


@functools.partial(jax.jit, static_argnames=("block_rows", "num_warps", "interpret"))
def forward(packed: PackedEnsemble, x: jax.Array, block_rows: int = 128, num_warps: int = 8,
            interpret: bool | None = None):
  """Every member's Gaussian for its rows: (mean, logvar), each [K, R, S].

  Args:
    packed: from :func:`pack`.
    x: [K, R, I] (member k gets x[k]) or [R, I] (every member gets the same rows); raw,
      un-normalised inputs.
    block_rows: rows per kernel instance (a power of two >= 16).
    num_warps: Triton warps per instance.
    interpret: run in Pallas's interpreter; default: when the backend is not a GPU.
  """
  interpret, params = _launch(block_rows, num_warps, interpret)
  biggest = max(sum(blk.shape[1] * blk.shape[2] * blk.dtype.itemsize
                    for row in layer for blk in row) for layer in packed.kernels)
  if not interpret and biggest > _SHARED_MEMORY_BYTES:
    raise ValueError(
        f"a padded layer of {biggest // 1024} KiB does not fit a GPU block's shared memory "
        f"({_SHARED_MEMORY_BYTES // 1024} KiB); pack with compute_dtype='bfloat16' or "
        "split_hidden=True, or use kernel='xla'")
  first, last = packed.kernels[0], packed.kernels[-1]
  if len(first) != 1 or len(last[0]) != 1:
    raise ValueError("the input and output sizes must be packed as single blocks")
  k, i_pad = first[0][0].shape[:2]
  o_pad = last[0][0].shape[2]
  s = packed.max_logvar.shape[-1]
  shared = x.ndim == 2
  r = x.shape[-2]
  r_pad = -(-r // block_rows) * block_rows
  x = _pad_to(_pad_to(x, x.ndim - 1, i_pad), x.ndim - 2, r_pad)
  if shared:
    x_spec = pl.BlockSpec((block_rows, i_pad), lambda e, j: (j, 0))
  else:
    x_spec = pl.BlockSpec((None, block_rows, i_pad), lambda e, j: (e, j, 0))
  w_specs, operands, layout = [], [], []
  for layer, bias in zip(packed.kernels, packed.biases):
    blocks = [blk for row in layer for blk in row] + list(bias)
    w_specs += [pl.BlockSpec((None,) + a.shape[1:], lambda e, j: (e, 0, 0)) for a in blocks]
    operands += blocks
    layout.append((len(layer), len(bias)))
  out = pl.pallas_call(
      functools.partial(_mlp_kernel, layout=tuple(layout)),
      out_shape=jax.ShapeDtypeStruct((k, r_pad, o_pad), jnp.float32),
      grid=(k, r_pad // block_rows),
      in_specs=[x_spec] + w_specs,
      out_specs=pl.BlockSpec((None, block_rows, o_pad), lambda e, j: (e, j, 0)),
      interpret=interpret,
      compiler_params=params,
      name="ensemble_mlp",
  )(x, *operands)
  mean, raw = out[:, :r, :s], out[:, :r, s:2 * s]
  return mean, bound_logvar(raw, packed.max_logvar, packed.min_logvar)
