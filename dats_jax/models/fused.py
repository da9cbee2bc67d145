"""The ensemble's forward pass as one GPU kernel per call (Pallas, Triton backend), for planning.

Planning evaluates the elite members on a few thousand rows per step, 150 steps per action. XLA
runs a matmul per layer plus separate elementwise kernels for bias and swish, so activations
go to memory and back between layers (profiled on an H200: the GPU is busy, the small matmuls
and the memory-bound elementwise kernels take the time; benchmarks/README.md). Here one kernel
runs every layer of one member on a block of ``block_rows`` rows, the activations never leaving
the chip. Weights are packed once per plan
(:func:`pack`): the input normaliser is folded into the first layer, every size is padded with
zeros to a power of two (Triton's block shapes) and the kernels are cast to the compute dtype;
products accumulate in float32 and leave as float32. Off a GPU the same kernel runs in Pallas's
interpreter (tests; slow).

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
  """Planning-ready weights of K members (padded sizes marked with a prime)."""

  kernels: tuple       # per layer [K, I', O'] in the compute dtype
  biases: tuple        # per layer [K, 1, O'] float32
  max_logvar: jax.Array  # [K, 1, S]
  min_logvar: jax.Array  # [K, 1, S]


# Shared memory a Triton block may use on an H100/H200 (227 KiB); one layer's kernel lives there.
_SHARED_MEMORY_BYTES = 227 * 1024


def _pow2(n: int, least: int = 16) -> int:
  return max(least, 1 << (int(n) - 1).bit_length())


def _pad_to(x: jax.Array, axis: int, size: int) -> jax.Array:
  widths = [(0, 0)] * x.ndim
  widths[axis] = (0, size - x.shape[axis])
  return jnp.pad(x, widths)


def pack(params, normalizer, compute_dtype: str = "bfloat16") -> PackedEnsemble:
  """Packs EnsembleMLP parameters (leading axis K) and the input normaliser for :func:`forward`.

  The normaliser is folded into layer 0: ((x - m) / s) W + b = x (W / s) + (b - (m / s) W).
  """
  names = layer_names(sum(1 for n in params if n.startswith("layer_")))
  kernels, biases = [], []
  for i, name in enumerate(names):
    w, b = params[name]["kernel"], params[name]["bias"]           # [K, I, O], [K, 1, O]
    if i == 0:
      scale = 1.0 / normalizer.std
      b = b - jnp.einsum("i,kio->ko", normalizer.mean * scale, w,
                         precision=jax.lax.Precision.HIGHEST)[:, None, :]
      w = w * scale[None, :, None]
    w = _pad_to(_pad_to(w, 1, _pow2(w.shape[1])), 2, _pow2(w.shape[2]))
    kernels.append(w.astype(compute_dtype))
    biases.append(_pad_to(b, 2, _pow2(b.shape[2])).astype(jnp.float32))
  return PackedEnsemble(tuple(kernels), tuple(biases), params["max_logvar"],
                        params["min_logvar"])


def _mlp_kernel(x_ref, *refs, num_layers: int):
  o_ref = refs[-1]
  h = x_ref[...].astype(jnp.float32)
  for i in range(num_layers):
    w, b = refs[2 * i], refs[2 * i + 1]
    h = jnp.dot(h.astype(w.dtype), w[...], preferred_element_type=jnp.float32) + b[...]
    if i < num_layers - 1:
      h = h / (1.0 + jnp.exp(-h))   # swish
  o_ref[...] = h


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
  if block_rows < 16 or block_rows & (block_rows - 1):
    raise ValueError(f"block_rows must be a power of two >= 16, got {block_rows}")
  if interpret is None:
    interpret = jax.default_backend() != "gpu"
  biggest = max(w.shape[1] * w.shape[2] * w.dtype.itemsize for w in packed.kernels)
  if not interpret and biggest > _SHARED_MEMORY_BYTES:
    raise ValueError(
        f"a padded layer of {biggest // 1024} KiB does not fit a GPU block's shared memory "
        f"({_SHARED_MEMORY_BYTES // 1024} KiB); pack with compute_dtype='bfloat16' or use "
        "kernel='xla'")
  k = packed.kernels[0].shape[0]
  i_pad = packed.kernels[0].shape[1]
  o_pad = packed.kernels[-1].shape[2]
  s = packed.max_logvar.shape[-1]
  shared = x.ndim == 2
  r = x.shape[-2]
  r_pad = -(-r // block_rows) * block_rows
  x = _pad_to(_pad_to(x, x.ndim - 1, i_pad), x.ndim - 2, r_pad)
  if shared:
    x_spec = pl.BlockSpec((block_rows, i_pad), lambda e, j: (j, 0))
  else:
    x_spec = pl.BlockSpec((None, block_rows, i_pad), lambda e, j: (e, j, 0))
  w_specs = []
  for w, b in zip(packed.kernels, packed.biases):
    w_specs.append(pl.BlockSpec((None,) + w.shape[1:], lambda e, j: (e, 0, 0)))
    w_specs.append(pl.BlockSpec((None,) + b.shape[1:], lambda e, j: (e, 0, 0)))
  params = None
  if not interpret:
    from jax.experimental.pallas import triton as plgpu
    params = plgpu.CompilerParams(num_warps=num_warps, num_stages=1)
  out = pl.pallas_call(
      functools.partial(_mlp_kernel, num_layers=len(packed.kernels)),
      out_shape=jax.ShapeDtypeStruct((k, r_pad, o_pad), jnp.float32),
      grid=(k, r_pad // block_rows),
      in_specs=[x_spec] + w_specs,
      out_specs=pl.BlockSpec((None, block_rows, o_pad), lambda e, j: (e, j, 0)),
      interpret=interpret,
      compiler_params=params,
      name="ensemble_mlp",
  )(x, *[a for pair in zip(packed.kernels, packed.biases) for a in pair])
  mean, raw = out[:, :r, :s], out[:, :r, s:2 * s]
  return mean, bound_logvar(raw, packed.max_logvar, packed.min_logvar)
