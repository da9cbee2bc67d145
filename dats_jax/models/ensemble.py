"""Probabilistic ensemble network (the "PE" of PETS; Chua et al. 2018, Sec. 4).

E members are evaluated together as batched matrix products: every kernel has a leading ensemble
axis, so one ``einsum`` per layer serves all members (no vmap over modules, no Python loop). Each
member outputs a Gaussian: a mean and a log-variance per output, the log-variance softly bounded
by learned bounds (PETS, Appendix A.1):

    logvar = max_lv - softplus(max_lv - raw);  logvar = min_lv + softplus(logvar - min_lv)

Outside this module only parameter pytrees travel (``init`` / ``apply``).
"""

from __future__ import annotations

from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _trunc_normal_init(fan_in: int):
  # PETS's initialiser: truncated normal with std 1 / (2 sqrt(fan_in)).
  std = 1.0 / (2.0 * jnp.sqrt(fan_in))
  def init(key, shape, dtype=jnp.float32):
    return std * jax.random.truncated_normal(key, -2.0, 2.0, shape, dtype)
  return init


def round_operand(x: jax.Array, dtype) -> jax.Array:
  """x as a matmul operand of ``dtype``; fp8 saturates at its largest finite value (as
  Hopper's cvt .satfinite does) where a plain cast would give NaN or inf."""
  dtype = jnp.dtype(dtype)
  if dtype.itemsize == 1 and jnp.issubdtype(dtype, jnp.floating):
    big = float(jnp.finfo(dtype).max)
    x = jnp.clip(x, -big, big)
  return x.astype(dtype)


class EnsembleDense(nn.Module):
  """A dense layer per member: x [E, B, I] -> [E, B, O].

  ``compute_dtype`` (e.g. bfloat16) casts the matmul operands; products accumulate and leave
  in float32, and the parameters stay float32.
  """

  ensemble_size: int
  features: int
  compute_dtype: str = "float32"

  @nn.compact
  def __call__(self, x: jax.Array) -> jax.Array:
    fan_in = x.shape[-1]
    kernel = self.param("kernel", _trunc_normal_init(fan_in),
                        (self.ensemble_size, fan_in, self.features))
    bias = self.param("bias", nn.initializers.zeros, (self.ensemble_size, 1, self.features))
    if self.compute_dtype != "float32":
      dt = jnp.dtype(self.compute_dtype)
      y = jnp.einsum("ebi,eio->ebo", round_operand(x, dt), round_operand(kernel, dt),
                     preferred_element_type=jnp.float32)
      return y + bias
    return jnp.einsum("ebi,eio->ebo", x, kernel) + bias


class EnsembleMLP(nn.Module):
  """E Gaussian MLPs with swish activations: x [E, B, I] -> (mean, logvar), each [E, B, O]."""

  ensemble_size: int
  hidden_sizes: Sequence[int]
  out_size: int
  max_logvar_init: float = 0.5
  min_logvar_init: float = -10.0
  compute_dtype: str = "float32"

  @nn.compact
  def __call__(self, x: jax.Array):
    for i, width in enumerate(self.hidden_sizes):
      x = nn.swish(EnsembleDense(self.ensemble_size, width, self.compute_dtype,
                                 name=f"layer_{i}")(x))
      if self.compute_dtype != "float32":
        # The next matmul rounds its operand to compute_dtype anyway; storing the activation
        # rounded halves the bytes between layers and changes no result.
        x = round_operand(x, self.compute_dtype)
    out = EnsembleDense(self.ensemble_size, 2 * self.out_size, self.compute_dtype,
                        name="output")(x)
    mean, raw = out[..., : self.out_size], out[..., self.out_size:]
    shape = (self.ensemble_size, 1, self.out_size)
    max_lv = self.param("max_logvar", nn.initializers.constant(self.max_logvar_init), shape)
    min_lv = self.param("min_logvar", nn.initializers.constant(self.min_logvar_init), shape)
    return mean, bound_logvar(raw, max_lv, min_lv)


def bound_logvar(raw: jax.Array, max_logvar: jax.Array, min_logvar: jax.Array) -> jax.Array:
  """The soft log-variance bounds of PETS (see the module docstring)."""
  logvar = max_logvar - jax.nn.softplus(max_logvar - raw)
  return min_logvar + jax.nn.softplus(logvar - min_logvar)


def layer_names(num_hidden: int) -> list[str]:
  """Names of the dense layers in order (for per-layer weight decay)."""
  return [f"layer_{i}" for i in range(num_hidden)] + ["output"]
