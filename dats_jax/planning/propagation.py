"""Trajectory-sampling propagators (PETS, Sec. 5): how particles move through the ensemble.

A propagator is ``propagate(key, params, obs [N, P, S], action [N, P, A]) -> next [N, P, S]``.
With K elite members and P particles per candidate (P divisible by K where members are split):

* ``ts1``:        every step each particle re-draws its member, each member samples from its
                  Gaussian. The draw is stratified: within every block of K consecutive
                  particles the members are a fresh random permutation, so each member gets
                  exactly N*P/K particles (as mbrl-lib's global shuffle does) while each
                  particle's member is uniform and independent across steps. This costs two
                  gathers along an axis of length K instead of a sort and a scatter of all N*P
                  rows;
* ``tsinf``:      particle p keeps member p mod K for the whole horizon and samples from it;
* ``expectation`` ("E"): the mean over members of their means; deterministic;
* ``single``      ("DS"): the first elite member's mean; deterministic.

In ``ts1``/``tsinf`` each member sees only its own N*P/K particles: one batched matmul per
layer, no member's work wasted. A propagator may carry ``prepare(params) -> params``, which
the planner runs once per plan before any roll-out. ``true_propagator`` wraps a known dynamics
function for tests and oracle planning.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp

from dats_jax.models import (fp8_rollout, fused, fused_rollout, fused_wgmma, hashed_noise,
                             wgmma_rollout)
from dats_jax.models.dynamics import ModelState

PROPAGATIONS = ("ts1", "tsinf", "expectation", "single")
ALIASES = {"TS1": "ts1", "TSinf": "tsinf", "TS-inf": "tsinf", "E": "expectation",
           "DS": "single"}


# where wgmma-rollout draws TSinf's noise (make_model_propagator's ``draws``)
DRAWS = ("kernel", "xla", "kernel-early")

def canonical_propagation(name: str) -> str:
  name = ALIASES.get(name, name)
  if name not in PROPAGATIONS:
    raise ValueError(f"propagation must be one of {PROPAGATIONS} (or {tuple(ALIASES)}), "
                     f"got {name!r}")
  return name


COMPUTE_DTYPES = ("float32", "bfloat16", "float8_e4m3fn", "float8_e5m2")
# fp8 operand types: on kernel "xla" an emulation (operands rounded, saturating, to fp8;
# products in float32), a study of what fp8 does to the plans; float8_e4m3fn also runs
# "wgmma-rollout"'s fp8 kernel (dats_jax.models.fp8_rollout; experimental)
FP8_DTYPES = ("float8_e4m3fn", "float8_e5m2")


def fp8_problem(compute_dtype: str, kernel: str, *, draws=None, half_chunks=None, stagger=None,
                activations: str = "smem", hidden_multiple=None, swish=None) -> str | None:
  """Why this fp8 configuration cannot run (None where it can): fp8 runs on kernel "xla", and
  float8_e4m3fn on "wgmma-rollout" with whole chunks (``stagger`` True: each layer in column
  blocks, a block's swish beside the next's MMAs; False or None: not), activations in shared
  memory, the noise drawn in the kernel, the default padding and swish "exact", "tanh" or
  "tanh-f16" (the fp8 kernel's own, ``fp8_rollout.SWISH_FP8``; "tanh-bf16" does not build
  there: Mosaic GPU converts bf16 to fp8 only from PTX ISA 9.2)."""
  if compute_dtype not in FP8_DTYPES or kernel == "xla":
    return None
  if kernel != "wgmma-rollout" or compute_dtype != "float8_e4m3fn":
    return (f"compute_dtype {compute_dtype!r} runs on kernel 'xla' (and float8_e4m3fn on "
            f"'wgmma-rollout'); got {kernel!r}")
  if (half_chunks or stagger not in (None, False, True) or activations != "smem"
          or hidden_multiple not in (None, 64, fp8_rollout.NARROW)
          or draws not in (None, "kernel", "kernel-early")
          or swish not in (None, *fp8_rollout.SWISH_FP8)):
    return ("kernel 'wgmma-rollout' on float8_e4m3fn streams whole chunks (half_chunks off; "
            "stagger True, False or None, not 'across'), keeps activations in 'smem', pads "
            f"hidden layers to a multiple of {fp8_rollout.NARROW} (hidden_multiple None or "
            f"{fp8_rollout.NARROW}: the narrow layout, unstaggered) or 128 (64, or staggered), "
            f"draws its noise in the kernel (draws 'kernel', or 'kernel-early' unstaggered) "
            f"and computes swish as one of "
            f"{', '.join(fp8_rollout.SWISH_FP8)}")
  if draws == "kernel-early" and stagger:
    return "the fp8 kernel draws early (draws 'kernel-early') unstaggered only"
  if hidden_multiple == fp8_rollout.NARROW and stagger:
    return (f"the fp8 kernel's narrow layout (hidden_multiple {fp8_rollout.NARROW}) is "
            f"unstaggered: pass stagger False or None")
  return None
KERNELS = ("xla", "fused", "fused-split", "wgmma", "rollout", "wgmma-rollout")
ROLLOUT_PROPAGATIONS = ("expectation", "single", "tsinf")   # those kernel "rollout" runs


def fp8_early_draws(draws: str | None) -> bool | None:
  """The fp8 kernel's ``early_draws`` for the planner's ``draws``: "kernel-early" on,
  "kernel" off, None the kernel's choice (on where unstaggered)."""
  return {"kernel-early": True, None: None}.get(draws, False)


def _to_members(x: jax.Array, k: int) -> jax.Array:
  """[..., N, P, D] -> [K, ..., N * P/K, D]: particle p goes to member p mod K (TSinf)."""
  *lead, n, p, d = x.shape
  x = jnp.moveaxis(x.reshape(*lead, n, p // k, k, d), -2, 0)
  return x.reshape(k, *lead, n * p // k, d)


def _from_members(y: jax.Array, n: int, p: int) -> jax.Array:
  """Inverse of :func:`_to_members`: [K, ..., N * P/K, D] -> [..., N, P, D]."""
  k, *lead, _, d = y.shape
  y = jnp.moveaxis(y.reshape(k, *lead, n, p // k, d), 0, -2)
  return y.reshape(*lead, n, p, d)


def make_model_propagator(model, propagation: str, compute_dtype: str = "float32",
                          kernel: str = "xla", block_rows: int = 128, num_warps: int = 8,
                          activations: str = "smem", swish: str = "tanh",
                          overlap: bool = True, half_chunks: bool | None = None,
                          stagger: bool | str | None = None, draws: str | None = None,
                          hidden_multiple: int | None = None, turns: bool | None = None,
                          state_columns: int | None = None, carry_state: bool | None = None,
                          candidate_actions: bool | None = None,
                          paired_draws: bool | None = None, live_units: bool | None = None):
  """A propagator over a :class:`~dats_jax.models.DynamicsModel`.

  ``params`` is the model's ModelState, or what ``propagate.prepare(state)`` returned (the
  planner calls it once per plan, so that elite selection and weight packing stay out of the
  roll-out loop).

  Args:
    model: the dynamics model.
    propagation: one of :data:`PROPAGATIONS` (or an alias).
    compute_dtype: "bfloat16" runs the ensemble's matmuls on bf16 operands (float32
      accumulation and state): about twice the matrix rate and half the activation bytes on a
      GPU. "float8_e4m3fn" and "float8_e5m2" on kernel "xla" round the operands to fp8,
      saturating at the type's largest finite value as Hopper's conversions do, and multiply
      them in float32: what fp8 does to the plans
      (:func:`dats_jax.benchmarking.precision_check`), not a faster planner;
      "float8_e4m3fn" on "wgmma-rollout" runs its fp8 kernel
      (:mod:`dats_jax.models.fp8_rollout`; experimental, whole chunks, draws in the
      kernel), which computes what the emulation does (:func:`fp8_problem`).
    kernel: "xla" (one batched matmul per layer), "fused" (all layers in one Pallas kernel,
      :mod:`dats_jax.models.fused`; ``block_rows`` and ``num_warps`` tune it) or
      "fused-split" (the same with hidden sizes padded to multiples of 16 in power-of-two
      blocks instead of to a power of two), "wgmma" (all layers in one Mosaic GPU kernel on
      Hopper's warp-group MMA, :mod:`dats_jax.models.fused_wgmma`; bf16 only), or "rollout" (E, single and TSinf: the planner rolls
      the whole horizon in one Pallas kernel per CEM iteration through ``propagate.rollout``;
      single steps, e.g. the DATS prefix, stay on XLA; TSinf's noise is drawn once per
      roll-out, so its samples differ from the step-by-step propagator's), or
      "wgmma-rollout" (TSinf, bf16: the whole horizon in one Mosaic GPU kernel per CEM
      iteration, :mod:`dats_jax.models.wgmma_rollout`; single steps on XLA as for "rollout";
      ``activations`` "smem" or "registers" says where its hidden activations stay).
    swish, overlap: the wgmma kernels' options (:func:`fused_wgmma.forward`): swish "tanh"
      (one approximate tanh an element; the default) or "exact", and whether a weight chunk's
      MMAs overlap the previous chunk's wait (the default); other kernels ignore them.
    half_chunks: "wgmma-rollout" streams each weight chunk as two of half the columns
      (:func:`wgmma_rollout.rollout_sampled`; experimental), with ``stagger`` computing each
      layer's left half's swish during its right half's last MMAs (and with "across" its right
      half's during the next layer's first MMAs); both None: the kernel's choice
      (:func:`wgmma_rollout.chunk_options`); other kernels ignore both.
    draws: where "wgmma-rollout" draws TSinf's noise: "kernel" (each step in the kernel, from
      two seed words a member: :func:`hashed_noise.kernel_noise`; the default) or "xla"
      (``jax.random.normal`` before the kernel, which reads it each step: 0.13 ms of each
      CEM iteration's 0.59 ms went to drawing and padding it on an H200, and the walker2d
      TSinf planner took 1.15x the time, benchmarks/README.md), or "kernel-early" (in the
      kernel, each step's draws computed while the heads' last product runs instead of after
      it: the same numbers; experimental: x1.007 of the default's time on an H200; the fp8
      kernel draws them while the last hidden layer's product runs, its default unstaggered:
      see ``carry_state``); other kernels draw with XLA.
    hidden_multiple: "wgmma-rollout" pads hidden layers to a multiple of 64 (None: the
      default) or of 16 (experimental: 208 against 256 for 200 units, operands in the 32-byte
      swizzle, whole chunks; :func:`wgmma_rollout.pack_rollout`; the same plans at 1.126x the
      default's time on an H200); the fp8 kernel pads to a multiple of 32 (None or 32: the
      narrow layout, 224 for 200 units, the 32-byte swizzle; unstaggered; x0.967 of 128's plan
      time on an H200: ``fp8_rollout.default_hidden_multiple``) or of 128 (64, or staggered);
      other kernels ignore it.
    turns: "wgmma-rollout" at 128 rows: the two compute warp groups take turns to issue
      their products' MMAs (``pingpong`` of both kernels; None: on for fp8 unstaggered, off
      for bf16; bf16 with turns is experimental); other kernels ignore it.
    state_columns: the fp8 kernel's padded state columns, 64 or 32 (S <= 32:
      ``fp8_rollout.pack``; None: 32 where S <= 32, which took x0.946 of 64's plan time on an
      H100, benchmarks/README.md); other kernels ignore it.
    carry_state: the fp8 kernel keeps each step's states in registers for the next step's
      layer-0 operand (``fp8_rollout.rollout_sampled``'s ``carry_state``; None or True: on,
      False: off; the same numbers); other kernels ignore it. With ``draws`` None the fp8
      kernel draws its noise early where unstaggered (``early_draws``; "kernel": not). The two
      took the walker2d TSinf planner from 2.091 to 1.880 ms a plan on an H200 (x0.899, the
      same actions; benchmarks/results/carry_h200_686685f/).
    candidate_actions: the fp8 kernel takes the candidates' actions one row a candidate
      (``fp8_rollout.rollout_sampled``'s candidate layout: an operand P / E times smaller,
      the same states and draws) where ``rollout`` is given actions shared by each
      candidate's particles ([H, N, 1, A]) and the layout fits
      (``fp8_rollout.candidate_layout_fits``); None or True: on, False: off (x0.944 of the
      plan time on an H200, the same actions); other kernels ignore it.
    paired_draws: the fp8 kernel takes two draws from each noise hash, Box-Muller's cosine
      and sine (``fp8_rollout.rollout_sampled``'s ``paired_draws``: half the hashes, other
      draws from the same distribution); None or True: on, False: off; other kernels ignore
      it.
    live_units: the fp8 kernel computes each layer's swish for the model's units only and
      stores the padding up to its padded width as zeros (``rollout_sampled``'s
      ``live_hidden``: the same numbers); None or True: on, False: off; other kernels
      ignore it. Together with ``paired_draws`` they took the walker2d TSinf planner from
      1.819 to 1.698 ms a plan on an H200 (x0.933; benchmarks/results/paired_h200_1132668/).
  """
  if hidden_multiple not in (None, 16, 64, fp8_rollout.NARROW):
    raise ValueError(f"hidden_multiple must be 64 or 16 (or {fp8_rollout.NARROW} with the fp8 "
                     f"kernel), got {hidden_multiple!r}")
  if draws not in DRAWS + (None,):
    raise ValueError(f"draws must be one of {', '.join(DRAWS)}, got {draws!r}")
  in_kernel = draws != "xla" and kernel == "wgmma-rollout"
  mode = canonical_propagation(propagation)
  if compute_dtype not in COMPUTE_DTYPES:
    raise ValueError(f"compute_dtype must be one of {COMPUTE_DTYPES}, got {compute_dtype!r}")
  if kernel not in KERNELS:
    raise ValueError(f"kernel must be one of {KERNELS}, got {kernel!r}")
  fp8 = compute_dtype in FP8_DTYPES and kernel == "wgmma-rollout"
  problem = fp8_problem(compute_dtype, kernel, draws=draws, half_chunks=half_chunks,
                        stagger=stagger, activations=activations,
                        hidden_multiple=hidden_multiple, swish=swish)
  if problem:
    raise ValueError(problem)
  if hidden_multiple == fp8_rollout.NARROW and not fp8:
    raise ValueError(f"hidden_multiple {fp8_rollout.NARROW} is the fp8 kernel's narrow layout "
                     f"(kernel 'wgmma-rollout', compute_dtype 'float8_e4m3fn'); got {kernel!r}, "
                     f"{compute_dtype!r}")
  if kernel in ("wgmma", "wgmma-rollout") and compute_dtype != "bfloat16" and not fp8:
    raise ValueError(f"kernel {kernel!r} computes in bfloat16 (wgmma-rollout: or "
                     f"float8_e4m3fn); got compute_dtype {compute_dtype!r}")
  if kernel == "wgmma-rollout" and mode != "tsinf":
    raise ValueError(f"kernel 'wgmma-rollout' needs propagation tsinf; got {mode!r}")
  if kernel == "rollout" and mode not in ROLLOUT_PROPAGATIONS:
    raise ValueError(f"kernel 'rollout' needs propagation {', '.join(ROLLOUT_PROPAGATIONS)}; "
                     f"got {mode!r}")
  if kernel in ("rollout", "wgmma-rollout") and model.obs_preproc is not None:
    raise ValueError(f"kernel {kernel!r} needs raw [obs, action] inputs (no obs_preproc)")
  k = model.config.elites
  # wgmma-rollout: the chunk layout its options resolve to at the packed H'; where it streams
  # half chunks, prepare lays the ring out in halves once (not each CEM iteration's call)
  halved, halved_stagger = False, False
  if kernel == "wgmma-rollout" and not fp8:
    halved, halved_stagger = wgmma_rollout.chunk_options(
        wgmma_rollout.padded_hidden(model.config.hidden_sizes,
                                    hidden_multiple or wgmma_rollout.CHUNK),
        activations, overlap, half_chunks, stagger)

  def check_particles(p):
    if p % k:
      raise ValueError(f"particles ({p}) must be a multiple of the elite members ({k}) "
                       f"for {mode}")

  def prepare(state):
    if not isinstance(state, ModelState):
      return state                     # already prepared
    params = model.elite_params(state)
    if mode == "single":
      params = jax.tree_util.tree_map(lambda x: x[:1], params)
    if kernel == "rollout":
      return params, state.normalizer, fused_rollout.pack_rollout(
          params, state.normalizer, model.obs_size, model.absolute_targets, compute_dtype)
    if kernel == "wgmma":
      return fused_wgmma.pack(params, state.normalizer)
    if fp8:
      return params, state.normalizer, fp8_rollout.pack(
          params, state.normalizer, model.obs_size, model.absolute_targets,
          state_columns or fp8_rollout.default_state_columns(model.obs_size),
          fp8_rollout.default_hidden_multiple(hidden_multiple, stagger is True))
    if kernel == "wgmma-rollout":
      packed = wgmma_rollout.pack_rollout(params, state.normalizer, model.obs_size,
                                          model.absolute_targets,
                                          hidden_multiple or wgmma_rollout.CHUNK)
      if halved:
        packed = packed._replace(ring=wgmma_rollout.halve_ring(packed.ring, halved_stagger))
      return params, state.normalizer, packed
    if kernel != "xla":
      return fused.pack(params, state.normalizer, compute_dtype,
                        split_hidden=kernel == "fused-split")
    return params, state.normalizer

  def forward(prepared, x):
    """(mean, logvar) [K', B, S] of targets; x [K', B, I] or [B, I] for every member."""
    if kernel in ("fused", "fused-split"):
      return fused.forward(prepared, x, block_rows=block_rows, num_warps=num_warps)
    if kernel == "wgmma":
      return fused_wgmma.forward(prepared, x, block_rows=block_rows, swish=swish,
                                 overlap=overlap)
    params, norm = prepared[:2]
    if x.ndim == 2:
      x = jnp.broadcast_to(x, (params["max_logvar"].shape[0],) + x.shape)
    return model.apply(params, norm, x, compute_dtype)

  def predict(key, prepared, obs, action, sample):
    """Next observations [K', B, S] from obs [K', B, S] (or [B, S]), action alike."""
    mean, logvar = forward(prepared, model.inputs(obs, action))
    if sample:
      mean = mean + jnp.exp(0.5 * logvar) * jax.random.normal(key, mean.shape)
    return model.from_targets(obs, mean)

  def propagate(key, params, obs, action):
    params = prepare(params)
    n, p, s = obs.shape
    a = action.shape[-1]
    if mode in ("expectation", "single"):
      nxt = predict(key, params, obs.reshape(n * p, s), action.reshape(n * p, a), False)
      return nxt.mean(0).reshape(n, p, s)
    check_particles(p)
    if mode == "tsinf":
      nxt = predict(key, params, _to_members(obs, k), _to_members(action, k), True)
      return _from_members(nxt, n, p)
    key_perm, key_noise = jax.random.split(key)
    g = n * p // k
    # sigma[g, j]: member of particle j of block g; inv[g, e]: the particle member e takes.
    inv = jnp.argsort(jax.random.uniform(key_perm, (g, k)), axis=1)
    sigma = jnp.argsort(inv, axis=1)
    by_member = lambda x: jnp.swapaxes(
        jnp.take_along_axis(x.reshape(g, k, -1), inv[..., None], axis=1), 0, 1)  # [K, G, .]
    nxt = predict(key_noise, params, by_member(obs), by_member(action), True)  # [K, G, S]
    nxt = jnp.take_along_axis(jnp.swapaxes(nxt, 0, 1), sigma[..., None], axis=1)
    return nxt.reshape(n, p, s)

  early = fp8_early_draws(draws)

  def fp8_rollout_call(packed, x, acts, noise, candidates=False):
    return fp8_rollout.rollout_sampled(packed, x, acts, noise, block_rows=block_rows,
                                       swish=swish, stagger=stagger is True, pingpong=turns,
                                       carry_state=carry_state is not False, early_draws=early,
                                       candidates=candidates,
                                       paired_draws=paired_draws is not False,
                                       live_hidden=(max(model.config.hidden_sizes)
                                                    if live_units is not False else None))

  def rollout(key, params, obs, actions):
    """States [H, N, P, S] from obs [N, P, S] through actions [H, N, P, A] (or [H, N, 1, A]:
    each candidate's for all its particles), one kernel."""
    packed = prepare(params)[2]
    h, n, _, a = actions.shape
    p, s = obs.shape[1], obs.shape[-1]
    if (fp8 and candidate_actions is not False and actions.shape[2] == 1 and mode == "tsinf"
            and p % k == 0 and fp8_rollout.candidate_layout_fits(p // k, block_rows)):
      x = jnp.moveaxis(obs.reshape(n, p // k, k, s), 2, 0)        # [K, N, P/K, S]
      acts = actions[:, :, 0][None]                           # [1, H, N, A]: every member's
      traj = fp8_rollout_call(packed, x, acts, hashed_noise.noise_seeds(key, k), True)
      return jnp.moveaxis(traj, 0, -2).reshape(h, n, p, s)      # [K, H, N, P/K, S] -> particles
    actions = jnp.broadcast_to(actions, (h, n, p, a))
    if mode != "tsinf":
      traj = fused_rollout.rollout_expectation(packed, obs.reshape(n * p, s),
                                       actions.reshape(h, n * p, a), block_rows=block_rows,
                                       num_warps=num_warps)
      return traj.reshape(h, n, p, s)
    check_particles(p)
    noise = (hashed_noise.noise_seeds(key, k) if in_kernel else
             jax.random.normal(key, (k, h, n * p // k, s)))
    if fp8:
      traj = fp8_rollout_call(packed, _to_members(obs, k), _to_members(actions, k), noise)
    elif kernel == "wgmma-rollout":
      traj = wgmma_rollout.rollout_sampled(packed, _to_members(obs, k), _to_members(actions, k),
                                           noise, block_rows=block_rows,
                                           activations=activations, swish=swish,
                                           overlap=overlap, half_chunks=half_chunks,
                                           stagger=stagger, halved=halved,
                                           early_draws=draws == "kernel-early",
                                           pingpong=bool(turns))
    else:
      traj = fused_rollout.rollout_sampled(packed, _to_members(obs, k), _to_members(actions, k),
                                           noise, block_rows=block_rows, num_warps=num_warps)
    return _from_members(traj, n, p)                                 # traj [K, H, R/K, S]

  propagate.prepare = prepare
  propagate.forward = forward        # (prepared, x) -> (mean, logvar) [K', B, S]
  # Off a GPU the Mosaic GPU kernels run in an interpreter made of ordered callbacks, which a
  # loop of traced length cannot vmap (planner.rollout_prefix then masks a fixed-length scan).
  propagate.static_loops_only = (kernel in ("wgmma", "wgmma-rollout")
                                 and jax.default_backend() != "gpu")
  if kernel in ("rollout", "wgmma-rollout"):
    propagate.rollout = rollout
  return propagate


def true_propagator(dynamics: Callable[[jax.Array, jax.Array], jax.Array]):
  """A propagator from a known ``dynamics(obs [..., S], action [..., A]) -> [..., S]``."""
  def propagate(key, params, obs, action):
    del key, params
    return dynamics(obs, action)
  return propagate
