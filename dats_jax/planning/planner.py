"""Model-predictive control by CEM with trajectory sampling, delay-aware (DATS, Algorithm 2).

Given s_t and the n pending actions a_t .. a_{t+n-1}, each of P particles is first rolled through
the pending actions (once per particle, shared by every CEM candidate and with the same random
numbers for all of them, since the pending actions are the same), then through each candidate's
H optimised actions a_{t+n} .. a_{t+n+H-1}. A candidate's value is the particle-mean of the
rewards summed over all n + H steps (the pending part is the same for every candidate, so it
shifts all values alike but is reported), with rewards stopping at a predicted termination. The
planner returns a_{t+n}, the first optimised action. n is traced: one compiled planner serves
every n in [0, D_max], where D_max is the pending buffer's static length.

Delay-blind planning (the paper's "PETS n=1" baseline) skips the prefix and plans from s_t as if
actions acted at once. With ``horizon_includes_delay`` (the paper's code), the horizon H counts
the pending steps: only the first H - n optimised steps are scored.

Usage::

    planner = make_planner(PlannerConfig(...), propagate, task.reward_fn, task.termination_fn,
                           action_size=A)
    state = planner.init()                      # at every episode start
    action, state, metrics = planner.act(key, model_state, state, obs, pending, delay)
"""

from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from dats_jax.models import fp8_rollout
from dats_jax.planning.cem import CEMConfig, cem_optimize, rank_returns
from dats_jax.planning.propagation import (COMPUTE_DTYPES, DRAWS, FP8_DTYPES, KERNELS,
                                           ROLLOUT_PROPAGATIONS, canonical_propagation,
                                           fp8_problem, make_model_propagator)


# ``--planner-chunks`` names for wgmma-rollout's chunk layouts: PlannerConfig (and
# wgmma_rollout.rollout_sampled) half_chunks and stagger; leaving both None is the kernel's choice
CHUNK_LAYOUTS = {"whole": {"half_chunks": False, "stagger": False},
                 "halves": {"half_chunks": True, "stagger": False},
                 "staggered": {"half_chunks": True, "stagger": True},
                 "pipelined": {"half_chunks": True, "stagger": "across"}}


@dataclasses.dataclass(frozen=True)
class PlannerConfig:
  """Static planner sizes (defaults: the paper's code for walker2d; pendulum uses H = 50)."""

  horizon: int = 30        # H, optimised actions
  population: int = 500    # N
  elites: int = 50         # K
  iterations: int = 5
  alpha: float = 0.1
  particles: int = 20      # P
  propagation: str = "ts1"
  delay_aware: bool = True
  horizon_includes_delay: bool = False
  min_delay: int = 0       # the smallest delay act is given (static): the prefix's first
                           # min_delay steps run in a fixed-length scan, the rest in a loop of
                           # traced length; with delay_aware and horizon_includes_delay a
                           # candidate's last min_delay steps are never scored, so they are not
                           # rolled out either (the plan is the same for every delay >=
                           # min_delay; a smaller one plans wrongly)
  compute_dtype: str = "float32"   # "bfloat16": the model's matmuls on bf16 operands
  kernel: str = "xla"      # "fused" / "fused-split": the layers in one Pallas kernel; "wgmma":
                           # the same on Hopper's warp-group MMA (bf16); "rollout": the whole
                           # horizon in one (E, single, TSinf); "wgmma-rollout": the same on
                           # Hopper's warp-group MMA (TSinf, bf16)
  block_rows: int = 128    # fused kernels: rows per kernel instance (power of two >= 16;
                           # wgmma: 64 or 128, one or two compute warp groups)
  num_warps: int = 8       # fused kernel: Triton warps per instance (128 x 8 was fastest)
  activations: str = "smem"  # wgmma-rollout: hidden activations between layers in shared
                           # memory, or in "registers" (room for 5 ring slots; experimental)
  swish: str | None = None  # wgmma kernels: "tanh" (their default) computes swish through one
                           # approximate tanh an element, "exact" as h / (1 + exp(-h)),
                           # "tanh-bf16" on packed bf16 pairs (experimental; the fp8 kernel:
                           # "tanh-f16" on float16 pairs instead); other kernels: "exact"
                           # only; None: the kernel's default
  mma: str | None = None   # wgmma kernels: "overlap" (their default) issues each weight chunk's
                           # MMAs before the previous chunk's finish, "serial" waits; other
                           # kernels: "serial" only; None: the kernel's default
  half_chunks: bool | None = None  # wgmma-rollout, activations smem: each weight chunk
                           # streamed as two of half the columns, twice the ring slots
  stagger: bool | str | None = None  # with half_chunks and mma overlap: each layer's left
                           # half's swish runs while its right half's last chunks are
                           # multiplied; "across" (experimental): its right half's also runs
                           # while the next layer's first chunks are (hidden layers padded to
                           # 256). Both None: the kernel's choice, staggered half chunks where
                           # they apply (wgmma_rollout.chunk_options), whole chunks elsewhere.
                           # fp8 kernel (whole chunks): True staggers each layer's column
                           # blocks of 128 outputs; False or None does not, the compute warp
                           # groups taking turns to issue their MMAs (x0.968 of staggered's
                           # plan time on an H100, benchmarks/README.md)
  draws: str | None = None  # wgmma-rollout: TSinf's noise drawn in the kernel ("kernel", the
                           # default), by XLA before it ("xla"), or in the kernel while the
                           # heads' last product runs ("kernel-early", experimental; the fp8
                           # kernel: while the last hidden layer's runs, its default where
                           # unstaggered)
  unroll: int = 1          # horizon steps per loop iteration (H: no device loop over the
                           # horizon; longer compile, under 5% faster on an H200)
  cem_unroll: int = 1      # CEM iterations per device-loop step (``iterations``: none)
  hidden_multiple: int | None = None  # wgmma-rollout: hidden layers padded to a multiple of
                           # 64 (None) or 16 (experimental: 208 for 200 units, whole chunks;
                           # 1.126x the default's time on an H200, benchmarks/README.md);
                           # the fp8 kernel: of 32 (None, 32: 224 for 200 units where
                           # unstaggered, x0.967 of 128's plan time on an H200) or 128 (64)
  prefix_rollout: bool = True  # the prefix's min_delay steps through the propagator's
                           # whole-horizon rollout in one call, where it has one (else a step
                           # at a time)
  turns: bool | None = None  # wgmma-rollout at 128 rows: its two compute warp groups take
                           # turns to issue their products' MMAs (None: the kernel's choice,
                           # on for fp8 unstaggered, off for bf16; bf16 with turns is
                           # experimental: x1.095 of bf16's plan time on an H200)
  state_columns: int | None = None  # fp8 kernel: the states' padded columns, 64 or 32 (S <=
                           # 32: half the states' shared memory and heads; None: 32 where
                           # S <= 32, x0.946 of 64's plan time on an H100)
  carry_states: bool | None = None  # fp8 kernel: each step's states kept in registers for
                           # the next step's layer-0 operand (None: on; the same plans; with
                           # the early draws x0.899 of the plan time on an H200)
  candidate_actions: bool | None = None  # fp8 kernel: its action operand one row a
                           # candidate, copied in the kernel to the candidate's rows (P / E
                           # times fewer bytes; None: on where it fits; the same plans;
                           # x0.944 of the plan time on an H200)
  paired_draws: bool | None = None  # fp8 kernel: each of its noise hashes gives two draws,
                           # Box-Muller's cosine and sine (half the hashes; other draws from
                           # the same distribution; None: on; x0.986 of the plan time on an
                           # H200, x0.933 with live_units)
  live_units: bool | None = None  # fp8 kernel: each layer's swish computed for the model's
                           # units only, the padding stored as zeros (the same plans; None:
                           # on; x0.979 of the plan time on an H200)

  def __post_init__(self):
    if self.horizon < 1:
      raise ValueError(f"horizon must be >= 1, got {self.horizon}")
    if self.particles < 1:
      raise ValueError(f"particles must be >= 1, got {self.particles}")
    object.__setattr__(self, "propagation", canonical_propagation(self.propagation))
    if self.compute_dtype not in COMPUTE_DTYPES:
      raise ValueError(f"compute_dtype must be one of {', '.join(COMPUTE_DTYPES)}, got "
                       f"{self.compute_dtype!r}")
    problem = fp8_problem(self.compute_dtype, self.kernel, draws=self.draws,
                          half_chunks=self.half_chunks, stagger=self.stagger,
                          activations=self.activations, hidden_multiple=self.hidden_multiple,
                          swish=self.swish)
    if problem:
      raise ValueError(problem)
    if self.kernel not in KERNELS:
      raise ValueError(f"kernel must be one of {', '.join(KERNELS)}, got {self.kernel!r}")
    wgmma = self.kernel in ("wgmma", "wgmma-rollout")
    fp8_kernel = self.kernel == "wgmma-rollout" and self.compute_dtype in FP8_DTYPES
    if wgmma and self.compute_dtype != "bfloat16" and not fp8_kernel:
      raise ValueError(f"kernel {self.kernel!r} computes in bfloat16: pass "
                       f"compute_dtype='bfloat16'")
    if wgmma and self.block_rows not in (64, 128):
      raise ValueError(f"kernel {self.kernel!r} takes block_rows 64 or 128, got "
                       f"{self.block_rows}")
    if self.kernel == "wgmma-rollout" and self.propagation != "tsinf":
      raise ValueError(f"kernel 'wgmma-rollout' needs propagation tsinf; got "
                       f"{self.propagation!r}")
    if self.activations not in ("smem", "registers"):
      raise ValueError(f"activations must be smem or registers, got {self.activations!r}")
    if self.activations != "smem" and self.kernel != "wgmma-rollout":
      raise ValueError(f"activations={self.activations!r} is an option of kernel "
                       f"'wgmma-rollout', not {self.kernel!r}")
    if self.half_chunks and (self.kernel != "wgmma-rollout" or self.activations != "smem"):
      raise ValueError(f"half_chunks is an option of kernel 'wgmma-rollout' with activations "
                       f"'smem', not {self.kernel!r} with {self.activations!r}")
    for name, fast, plain in (("swish", "tanh", "exact"), ("mma", "overlap", "serial")):
      if getattr(self, name) is None:
        object.__setattr__(self, name, fast if wgmma else plain)
    fp8_own = tuple(f for f in fp8_rollout.SWISH_FP8 if f not in ("exact", "tanh"))
    if self.swish not in ("exact", "tanh", "tanh-bf16") + fp8_own * fp8_kernel:
      raise ValueError(f"swish must be exact, tanh or tanh-bf16 (or with the fp8 kernel "
                       f"{', '.join(fp8_own)}), got {self.swish!r}")
    if self.hidden_multiple not in (None, 16, 64) + (fp8_rollout.NARROW,) * fp8_kernel:
      raise ValueError(f"hidden_multiple must be 64 or 16 (or {fp8_rollout.NARROW} with the "
                       f"fp8 kernel), got {self.hidden_multiple!r}")
    if self.state_columns is not None and (self.state_columns not in (32, 64)
                                           or not fp8_kernel):
      raise ValueError(f"state_columns (32 or 64) is an option of the fp8 kernel "
                       f"(kernel 'wgmma-rollout', compute_dtype 'float8_e4m3fn'), got "
                       f"{self.state_columns!r} with {self.kernel!r}, {self.compute_dtype!r}")
    for name in ("carry_states", "candidate_actions", "paired_draws", "live_units"):
      if getattr(self, name) and not fp8_kernel:
        raise ValueError(f"{name} is an option of the fp8 kernel (kernel 'wgmma-rollout', "
                         f"compute_dtype 'float8_e4m3fn'), not {self.kernel!r} with "
                         f"{self.compute_dtype!r}")
    if self.hidden_multiple == 16 and (self.kernel != "wgmma-rollout" or self.half_chunks
                                       or self.stagger or self.activations != "smem"):
      raise ValueError("hidden_multiple=16 is an option of kernel 'wgmma-rollout' with whole "
                       "chunks (half_chunks and stagger False or None) and activations 'smem'")
    if self.draws not in DRAWS + (None,):
      raise ValueError(f"draws must be one of {', '.join(DRAWS)}, got {self.draws!r}")
    if self.stagger not in (None, False, True, "across"):
      raise ValueError(f"stagger must be False, True or 'across', got {self.stagger!r}")
    if self.stagger and not fp8_kernel and not (self.half_chunks is not False
                                                and self.mma == "overlap"):
      raise ValueError(f"stagger needs half_chunks and mma 'overlap', not half_chunks "
                       f"{self.half_chunks} with mma {self.mma!r}")
    if self.mma not in ("serial", "overlap"):
      raise ValueError(f"mma must be serial or overlap, got {self.mma!r}")
    for name, default in (("swish", "exact"), ("mma", "serial")):
      if getattr(self, name) != default and not wgmma:
        raise ValueError(f"{name}={getattr(self, name)!r} is an option of the wgmma kernels "
                         f"('wgmma', 'wgmma-rollout'), not {self.kernel!r}")
    if self.kernel == "rollout" and self.propagation not in ROLLOUT_PROPAGATIONS:
      raise ValueError(f"kernel 'rollout' needs propagation {', '.join(ROLLOUT_PROPAGATIONS)}; "
                       f"got {self.propagation!r}")
    if self.unroll < 1:
      raise ValueError(f"unroll must be >= 1, got {self.unroll}")
    if not 0 <= self.min_delay < self.horizon:
      raise ValueError(f"min_delay must be in [0, horizon={self.horizon}), got "
                       f"{self.min_delay}")
    if self.block_rows < 16 or self.block_rows & (self.block_rows - 1):
      raise ValueError(f"block_rows must be a power of two >= 16, got {self.block_rows}")
    if self.num_warps not in (1, 2, 4, 8, 16, 32):
      raise ValueError(f"num_warps must be a power of two <= 32, got {self.num_warps}")
    self.cem  # validates population / elites / iterations / alpha

  @property
  def cem(self) -> CEMConfig:
    return CEMConfig(self.population, self.elites, self.iterations, self.alpha,
                     self.cem_unroll)


class PlannerState(NamedTuple):
  mean: jax.Array  # [H, A] warm start: the last plan shifted by one step


def _as_given(params):
  return params


class Planner(NamedTuple):
  config: PlannerConfig
  init: Callable[[], PlannerState]
  act: Callable
  # params -> what ``act`` takes in their place without preparing them again (the
  # propagator's ``prepare``: e.g. the elites' weights packed for a kernel); calling it once
  # per model update instead of once per action takes the packing out of every plan
  prepare: Callable = _as_given


def rollout_prefix(key, propagate, reward_fn, termination_fn, params, obs, pending, delay,
                   particles: int, unroll: int = 1, static_steps: int = 0,
                   whole_steps: bool = True):
  """Rolls P particles from ``obs`` [S] through the first ``delay`` rows of ``pending`` [D, A].

  Only those ``delay`` steps run: the first ``static_steps`` (a static lower bound on the
  delay, e.g. ``PlannerConfig.min_delay``; at most D) in a scan of fixed length, the rest in a
  device loop of traced length, so a buffer sized for a sweep's largest delay costs a smaller
  delay nothing (vmapped over runs of several delays, the loop runs the largest one's). Step
  i draws its noise from the i-th key of ``split(key, D)``, whatever D and the delay. A
  propagator with a ``rollout`` attribute (the whole-horizon kernels) rolls the first
  ``static_steps`` in one call of it instead, from the first key (one kernel launch in place of
  a few small ones a step), unless ``whole_steps`` is False. A
  propagator marked ``static_loops_only`` (the Mosaic GPU interpreter's kernels, whose
  callbacks a traced-length loop cannot vmap) rolls all D steps and keeps the first
  ``delay``: the same result. ``unroll``: steps per iteration of the fixed-length scans.

  Returns (states [P, S], summed rewards [P], alive [P] as 0/1).
  """
  d, a = pending.shape
  carry = (jnp.broadcast_to(obs, (1, particles) + obs.shape), jnp.zeros((1, particles)),
           jnp.ones((1, particles)))
  if d == 0:
    return tuple(c[0] for c in carry)
  keys = jax.random.split(key, d)

  def step(i, x, ret, alive):
    act = jnp.broadcast_to(pending[i], (1, particles, a))
    nxt = propagate(keys[i], params, x, act)
    r = jnp.where(alive > 0, reward_fn(x, act, nxt), 0.0)
    return nxt, ret + r, alive * (1.0 - termination_fn(nxt))

  def scan(body, carry, steps):
    if len(steps) == 0:
      return carry
    return jax.lax.scan(body, carry, steps, unroll=min(unroll, len(steps)))[0]

  if getattr(propagate, "static_loops_only", False):
    def masked(carry, i):
      new = step(i, *carry)
      return jax.tree_util.tree_map(lambda n, o: jnp.where(i < delay, n, o), new, carry), None
    carry = scan(masked, carry, jnp.arange(d))
  else:
    m = min(max(int(static_steps), 0), d)
    whole = getattr(propagate, "rollout", None) if whole_steps else None
    if whole is not None and m > 0:
      x, ret, alive = carry
      acts = jnp.broadcast_to(pending[:m, None, None, :], (m, 1, particles, a))
      traj = whole(keys[0], params, x, acts)                        # [m, 1, P, S]
      r, alive_t, alive = _scored(reward_fn, termination_fn, x, acts, traj, alive)
      carry = (traj[-1], ret + jnp.sum(jnp.where(alive_t > 0, r, 0.0), axis=0), alive)
    else:
      carry = scan(lambda c, i: (step(i, *c), None), carry, jnp.arange(m))
    if m < d:
      n = jnp.clip(jnp.asarray(delay, jnp.int32), m, d)
      carry = jax.lax.fori_loop(m, n, lambda i, c: step(i, *c), carry)
  return tuple(c[0] for c in carry)


def _scored(reward_fn, termination_fn, x, acts, traj, alive):
  """Rewards [H, ...] of a trajectory ``traj`` [H, ..., S] rolled from ``x`` [..., S] through
  ``acts`` [H, ..., A], with ``alive`` [...] (0/1) before each step ([H, ...]: a step counts
  while every earlier state survived) and after the last."""
  prev = jnp.concatenate([x[None], traj[:-1]], axis=0)
  r = reward_fn(prev, acts, traj)
  survive = 1.0 - termination_fn(traj)
  ones = jnp.ones((1,) + survive.shape[1:])
  alive_t = alive[None] * jnp.cumprod(jnp.concatenate([ones, survive[:-1]], axis=0), axis=0)
  return r, alive_t, alive_t[-1] * survive[-1]


def rollout_candidates(key, propagate, reward_fn, termination_fn, params, x, alive, seqs,
                       weights, unroll: int = 1):
  """Summed weighted rewards [N, P] of candidates ``seqs`` [N, H, A] from particles x [P, S].

  ``alive`` [P] carries terminations from the prefix; ``weights`` [H] are 0/1 step weights;
  ``unroll`` steps run per loop iteration (the result does not depend on it). A propagator
  with a ``rollout(key, params, obs [N, P, S], actions [H, N, P, A]) -> [H, N, P, S]`` attribute
  rolls the whole horizon at once (given actions [H, N, 1, A], shared by each candidate's
  particles); rewards and terminations are then scored in one batch.
  """
  n, h, a = seqs.shape
  p = x.shape[0]
  xs = jnp.broadcast_to(x, (n,) + x.shape)
  alive = jnp.broadcast_to(alive, (n, p))
  whole = getattr(propagate, "rollout", None)
  if whole is not None:
    shared = jnp.swapaxes(seqs, 0, 1)[:, :, None, :]                 # [H, N, 1, A]
    acts = jnp.broadcast_to(shared, (h, n, p, a))
    traj = whole(key, params, xs, shared)                           # [H, N, P, S]
    r, alive_t, _ = _scored(reward_fn, termination_fn, xs, acts, traj, alive)   # [H, N, P]
    counted = (alive_t > 0) & (weights[:, None, None] > 0)
    return jnp.sum(jnp.where(counted, r, 0.0), axis=0)

  def body(carry, inp):
    xs, alive, ret = carry
    act, w, k = inp
    act = jnp.broadcast_to(act[:, None, :], (n, p, a))
    nxt = propagate(k, params, xs, act)
    r = jnp.where((alive > 0) & (w > 0), reward_fn(xs, act, nxt), 0.0)
    alive = alive * (1.0 - termination_fn(nxt))
    return (nxt, alive, ret + r), None

  init = (xs, alive, jnp.zeros((n, p)))
  (_, _, ret), _ = jax.lax.scan(body, init, (jnp.swapaxes(seqs, 0, 1), weights,
                                             jax.random.split(key, h)),
                                unroll=min(unroll, h))
  return ret


def make_planner(config: PlannerConfig, propagate, reward_fn, termination_fn,
                 action_size: int) -> Planner:
  """Builds the pure (init, act) pair.

  Args:
    config: static sizes.
    propagate: ``(key, params, obs [N, P, S], action [N, P, A]) -> [N, P, S]`` (see
      :mod:`dats_jax.planning.propagation`); its ``prepare`` attribute, if any, maps ``params``
      once per plan (``Planner.prepare``: call it once per model update and pass what it
      returns as ``params`` to skip that).
    reward_fn, termination_fn: the task's pure functions over batched observations.
    action_size: A; actions live in [-1, 1]^A.
  """
  h, p = config.horizon, config.particles
  # steps rolled out: a delay >= min_delay leaves the last min_delay ones unscored
  rolled = h - (config.min_delay if config.delay_aware and config.horizon_includes_delay else 0)
  prepare = getattr(propagate, "prepare", None)
  lower, upper = -jnp.ones(action_size), jnp.ones(action_size)
  init_var = jnp.full((h, action_size), (2.0) ** 2 / 16.0)  # (ub - lb)^2 / 16

  def init() -> PlannerState:
    return PlannerState(jnp.zeros((h, action_size)))

  def act(key, params, state: PlannerState, obs, pending, delay):
    """Plans a_{t+n}.

    Args:
      key: PRNG key.
      params: the propagator's parameters (e.g. a ModelState).
      state: warm start.
      obs: [S] current observation s_t.
      pending: [D_max, A] pending actions (first ``delay`` rows valid).
      delay: int scalar n in [0, D_max] (traced; at least ``config.min_delay``).

    Returns:
      (action [A], new state, metrics dict with plan/... keys).
    """
    key_prefix, key_cem = jax.random.split(key)
    if prepare is not None:
      params = prepare(params)
    if not config.delay_aware:
      delay = jnp.zeros((), jnp.int32)
      pending = pending[:0]
    x, pre_ret, alive = rollout_prefix(key_prefix, propagate, reward_fn, termination_fn,
                                       params, obs, pending, delay, p, config.unroll,
                                       config.min_delay, config.prefix_rollout)
    weights = jnp.ones(h)
    if config.horizon_includes_delay:
      weights = (jnp.arange(h) < h - delay).astype(jnp.float32)

    def objective(k, seqs):
      ret = rollout_candidates(k, propagate, reward_fn, termination_fn, params, x, alive,
                               seqs[:, :rolled], weights[:rolled], config.unroll)
      return rank_returns(jnp.mean(pre_ret[None] + ret, axis=1))

    res = cem_optimize(key_cem, objective, state.mean, init_var, lower, upper, config.cem)
    plan = res.elite_mean
    new_state = PlannerState(jnp.concatenate([plan[1:], jnp.zeros((1, action_size))], 0))
    metrics = {"plan/predicted_return": res.elite_return, "plan/best_return": res.best_return,
               "plan/prefix_return": jnp.mean(pre_ret)}
    return plan[0], new_state, metrics

  return Planner(config, init, act, prepare or _as_given)


def make_model_planner(config: PlannerConfig, model, reward_fn, termination_fn,
                       action_size: int) -> Planner:
  """:func:`make_planner` over a DynamicsModel, its propagator built from ``config``
  (propagation, compute_dtype, kernel, block_rows, num_warps, activations, swish, mma,
  half_chunks, stagger, draws, hidden_multiple, turns, state_columns, carry_states,
  candidate_actions, paired_draws, live_units);
  ``act`` takes a ModelState."""
  propagate = make_model_propagator(model, config.propagation, config.compute_dtype,
                                    config.kernel, config.block_rows, config.num_warps,
                                    config.activations, config.swish,
                                    config.mma == "overlap", config.half_chunks,
                                    config.stagger, config.draws, config.hidden_multiple,
                                    config.turns, config.state_columns,
                                    config.carry_states, config.candidate_actions,
                                    config.paired_draws, config.live_units)
  return make_planner(config, propagate, reward_fn, termination_fn, action_size)
