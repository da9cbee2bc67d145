"""Whole-horizon ensemble kernels (Pallas, Triton backend): a measured negative result.

:func:`rollout_expectation` goes one step further than :func:`dats_jax.models.fused.forward` for
E propagation: one kernel rolls a block of candidates through the whole horizon, evaluating every
member and averaging at each step, so a CEM iteration is one launch and the states stay on chip
between steps. :func:`rollout_sampled` does the same for TSinf: each kernel instance rolls one
member's particles, sampling its Gaussian with noise drawn beforehand. Both are tested against
the flax ensemble but are slower on a GPU than the per-step fused kernels
(benchmarks/README.md); the planner reaches them through ``kernel="rollout"``.

Letters: K members, R rows, S states, A actions, H horizon steps, H'_l hidden units of layer l.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax.experimental import pallas as pl

from dats_jax.models.ensemble import layer_names
from dats_jax.models.fused import _launch, _pad_to, _pow2, _swish, pack


class PackedRollout(NamedTuple):
  """Weights for :func:`rollout_expectation` and :func:`rollout_sampled`, leading axis K:
  layer 0 split into its state and action rows, the output layer into its mean and log-variance
  heads; sizes padded to powers of two (S', A', H'_l)."""

  state_kernel: jax.Array   # [K, S', H'_0], compute dtype
  action_kernel: jax.Array  # [K, A', H'_0]
  first_bias: jax.Array     # [K, 1, H'_0] float32
  kernels: tuple            # per hidden-to-hidden layer [K, H'_l, H'_{l+1}]
  biases: tuple             # per hidden-to-hidden layer [K, 1, H'_{l+1}] float32
  mean_kernel: jax.Array    # [K, H'_L, S']
  mean_bias: jax.Array      # [K, 1, S']
  logvar_kernel: jax.Array  # [K, H'_L, S']
  logvar_bias: jax.Array    # [K, 1, S']
  max_logvar: jax.Array     # [K, 1, S']
  min_logvar: jax.Array     # [K, 1, S']
  absolute: jax.Array       # [1, S'] 1.0 where the target is the next observation itself


def pack_rollout(params, normalizer, obs_size: int, absolute,
                 compute_dtype: str = "bfloat16") -> PackedRollout:
  """Packs EnsembleMLP parameters (leading axis K) for the whole-horizon kernels.

  ``absolute`` [S] marks the target dimensions that are predicted outright (the rest are
  deltas, next = obs + target). The network's inputs must be the raw [obs, action] (no
  observation pre-processing).
  """
  packed = pack(params, normalizer, compute_dtype)
  w0, b0 = packed.kernels[0][0][0], packed.biases[0][0]
  n_inputs = params[layer_names(1)[0]]["kernel"].shape[1]
  s_pad, a_pad = _pow2(obs_size), _pow2(n_inputs - obs_size)
  w_out, b_out = packed.kernels[-1][0][0], packed.biases[-1][0]
  head = lambda a, lo: _pad_to(a[:, :, lo:lo + obs_size], 2, s_pad)  # noqa: E731
  bound = lambda a: _pad_to(a, 2, s_pad)  # noqa: E731
  return PackedRollout(
      _pad_to(w0[:, :obs_size], 1, s_pad), _pad_to(w0[:, obs_size:n_inputs], 1, a_pad), b0,
      tuple(layer[0][0] for layer in packed.kernels[1:-1]),
      tuple(bias[0] for bias in packed.biases[1:-1]),
      head(w_out, 0), head(b_out, 0), head(w_out, obs_size), head(b_out, obs_size),
      bound(packed.max_logvar), bound(packed.min_logvar),
      _pad_to(jnp.asarray(absolute, jnp.float32)[None], 1, s_pad))


def _softplus(x):
  return jnp.maximum(x, 0.0) + jnp.log(1.0 + jnp.exp(-jnp.abs(x)))


def _last_hidden(s, a, ws, wa, b0, layers):
  """One member's last hidden activations [B, H'_L] from states s and actions a (refs)."""
  dot = lambda x, w: jnp.dot(x.astype(w.dtype), w[...],  # noqa: E731
                             preferred_element_type=jnp.float32)
  h = dot(s, ws) + dot(a, wa) + b0[...]
  for w, b in layers:
    h = dot(_swish(h), w) + b[...]
  return _swish(h)


def _head(h, w, b):
  return jnp.dot(h.astype(w.dtype), w[...], preferred_element_type=jnp.float32) + b[...]


def _rollout_mean_kernel(x_ref, a_ref, abs_ref, *refs, members: int, num_hidden: int,
                         horizon: int):
  """One row block through the whole horizon under the ensemble mean (E). refs: per member
  (state kernel, action kernel, first bias, (kernel, bias) per hidden layer, mean kernel, mean
  bias); the output last."""
  o_ref = refs[-1]
  per = 5 + 2 * num_hidden
  nets = [refs[per * k:per * (k + 1)] for k in range(members)]
  absolute = abs_ref[...]

  def step(t, s):
    a = a_ref[t]
    total = jnp.zeros_like(s)
    for net in nets:
      layers = [net[3 + 2 * i:5 + 2 * i] for i in range(num_hidden)]
      total = total + _head(_last_hidden(s, a, *net[:3], layers), *net[-2:])
    mean = total / members
    nxt = absolute * mean + (1.0 - absolute) * (s + mean)
    o_ref[t] = nxt
    return nxt

  jax.lax.fori_loop(0, horizon, step, x_ref[...].astype(jnp.float32))


def _rollout_sampled_kernel(x_ref, a_ref, eps_ref, abs_ref, *refs, num_hidden: int,
                            horizon: int):
  """One row block of one member through the whole horizon, sampling its Gaussian (TSinf).
  refs: state kernel, action kernel, first bias, (kernel, bias) per hidden layer, mean and
  log-variance heads (kernel, bias each), max and min log-variance; the output last."""
  o_ref = refs[-1]
  ws, wa, b0 = refs[:3]
  layers = [refs[3 + 2 * i:5 + 2 * i] for i in range(num_hidden)]
  mw, mb, lw, lb, max_lv, min_lv = refs[3 + 2 * num_hidden:-1]
  absolute = abs_ref[...]

  def step(t, s):
    h = _last_hidden(s, a_ref[t], ws, wa, b0, layers)
    logvar = max_lv[...] - _softplus(max_lv[...] - _head(h, lw, lb))
    logvar = min_lv[...] + _softplus(logvar - min_lv[...])
    target = _head(h, mw, mb) + jnp.exp(0.5 * logvar) * eps_ref[t]
    nxt = absolute * target + (1.0 - absolute) * (s + target)
    o_ref[t] = nxt
    return nxt

  jax.lax.fori_loop(0, horizon, step, x_ref[...].astype(jnp.float32))


def _member_weights(packed: PackedRollout) -> list:
  """One member-stacked array [K, ...] per kernel operand, in the kernels' ref order."""
  out = [packed.state_kernel, packed.action_kernel, packed.first_bias]
  for w, b in zip(packed.kernels, packed.biases):
    out += [w, b]
  return out + [packed.mean_kernel, packed.mean_bias]


@functools.partial(jax.jit, static_argnames=("block_rows", "num_warps", "interpret"))
def rollout_expectation(packed: PackedRollout, x0: jax.Array, actions: jax.Array,
                        block_rows: int = 32, num_warps: int = 4,
                        interpret: bool | None = None) -> jax.Array:
  """States [H, R, S] of R rows rolled through H actions under the ensemble mean, one kernel.

  Step t: next = mean over the K members of the predicted next observation, as E propagation
  does step by step; the activations and the state never leave the chip between steps.

  Args:
    packed: from :func:`pack_rollout`.
    x0: [R, S] start states.
    actions: [H, R, A] actions of each row at each step.
    block_rows: rows per kernel instance (a power of two >= 16).
    num_warps: Triton warps per instance.
    interpret: run in Pallas's interpreter; default: when the backend is not a GPU.
  """
  interpret, params = _launch(block_rows, num_warps, interpret)
  h, r, _ = actions.shape
  s = x0.shape[-1]
  members = packed.state_kernel.shape[0]
  s_pad, a_pad = packed.state_kernel.shape[1], packed.action_kernel.shape[1]
  # Triton block sides are powers of two: the horizon too (steps >= h are left unused)
  r_pad, h_pad = -(-r // block_rows) * block_rows, _pow2(h, 1)
  x0 = _pad_to(_pad_to(x0, 1, s_pad), 0, r_pad)
  actions = _pad_to(_pad_to(_pad_to(actions, 2, a_pad), 1, r_pad), 0, h_pad)
  # one operand per member, so that no block has K (rarely a power of two) as a side
  weights = [w[k] for k in range(members) for w in _member_weights(packed)]
  whole = lambda a: pl.BlockSpec(a.shape, lambda j: (0, 0))  # noqa: E731  (2-D weights)
  out = pl.pallas_call(
      functools.partial(_rollout_mean_kernel, members=members,
                        num_hidden=len(packed.kernels), horizon=h),
      out_shape=jax.ShapeDtypeStruct((h_pad, r_pad, s_pad), jnp.float32),
      grid=(r_pad // block_rows,),
      in_specs=[pl.BlockSpec((block_rows, s_pad), lambda j: (j, 0)),
                pl.BlockSpec((h_pad, block_rows, a_pad), lambda j: (0, j, 0)),
                whole(packed.absolute)] + [whole(w) for w in weights],
      out_specs=pl.BlockSpec((h_pad, block_rows, s_pad), lambda j: (0, j, 0)),
      interpret=interpret,
      compiler_params=params,
      name="ensemble_rollout_mean",
  )(x0, actions, packed.absolute, *weights)
  return out[:h, :r, :s]


@functools.partial(jax.jit, static_argnames=("block_rows", "num_warps", "interpret"))
def rollout_sampled(packed: PackedRollout, x0: jax.Array, actions: jax.Array, noise: jax.Array,
                    block_rows: int = 32, num_warps: int = 4,
                    interpret: bool | None = None) -> jax.Array:
  """States [K, H, R, S]: member k's R rows rolled through H actions, sampling its Gaussian.

  Step t: next = from_targets(s, mean_k + exp(logvar_k / 2) * noise[k, t]), as TSinf
  propagation does step by step with the particles of member k; one kernel for the horizon.

  Args:
    packed: from :func:`pack_rollout`.
    x0: [K, R, S] start states of each member's rows.
    actions: [K, H, R, A].
    noise: [K, H, R, S] standard normal draws.
    block_rows, num_warps, interpret: as for :func:`rollout_expectation`.
  """
  interpret, params = _launch(block_rows, num_warps, interpret)
  k, h, r, _ = actions.shape
  s = x0.shape[-1]
  s_pad, a_pad = packed.state_kernel.shape[1], packed.action_kernel.shape[1]
  # Triton block sides are powers of two: the horizon too (steps >= h are left unused)
  r_pad, h_pad = -(-r // block_rows) * block_rows, _pow2(h, 1)
  x0 = _pad_to(_pad_to(x0, 2, s_pad), 1, r_pad)

  def pad_steps(x, size):
    return _pad_to(_pad_to(_pad_to(x, 3, size), 2, r_pad), 1, h_pad)
  actions, noise = pad_steps(actions, a_pad), pad_steps(noise, s_pad)
  weights = _member_weights(packed) + [packed.logvar_kernel, packed.logvar_bias,
                                       packed.max_logvar, packed.min_logvar]
  member = lambda a: pl.BlockSpec((None,) + a.shape[1:], lambda e, j: (e, 0, 0))  # noqa: E731
  steps = lambda size: pl.BlockSpec((None, h_pad, block_rows, size),  # noqa: E731
                                    lambda e, j: (e, 0, j, 0))
  out = pl.pallas_call(
      functools.partial(_rollout_sampled_kernel, num_hidden=len(packed.kernels), horizon=h),
      out_shape=jax.ShapeDtypeStruct((k, h_pad, r_pad, s_pad), jnp.float32),
      grid=(k, r_pad // block_rows),
      in_specs=[pl.BlockSpec((None, block_rows, s_pad), lambda e, j: (e, j, 0)),
                steps(a_pad), steps(s_pad),
                pl.BlockSpec(packed.absolute.shape, lambda e, j: (0, 0))]
               + [member(w) for w in weights],
      out_specs=steps(s_pad),
      interpret=interpret,
      compiler_params=params,
      name="ensemble_rollout_sampled",
  )(x0, actions, noise, packed.absolute, *weights)
  return out[:, :h, :r, :s]
