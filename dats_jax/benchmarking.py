"""Timing of the planner and the model trainer, compile time apart from run time.

Functions here return plain dicts (no printing); ``benchmarks/*.py`` and ``dats-jax bench``
write them as JSON together with :func:`~dats_jax.provenance.environment` (device, versions,
commit, date).
"""

from __future__ import annotations

import functools
import json
import math
import statistics
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from dats_jax.models import DynamicsModel, EnsembleConfig, replay_add, replay_init
from dats_jax.planning import (PlannerConfig, make_model_planner, make_model_propagator,
                               make_planner)
from dats_jax.planning.propagation import fp8_early_draws
from dats_jax.provenance import environment

# The paper's planning problems (facts.md): planning horizon, state and action sizes.
PLANNER_PROBLEMS = {
    "pendulum": dict(obs_size=3, action_size=1, horizon=50),
    "walker2d": dict(obs_size=17, action_size=6, horizon=30),
}


def write_record(name: str, out: str | None = None, **parts) -> str:
  """The JSON record {"benchmark": name, "environment": ..., **parts}; written to ``out``
  when given. Returns the text."""
  text = json.dumps({"benchmark": name, "environment": environment(), **parts}, indent=2)
  if out:
    with open(out, "w") as f:
      f.write(text + "\n")
  return text


def time_jitted(fn, *args, repeats: int = 10, warmup_s: float = 0.25) -> dict:
  """Compiles ``jax.jit(fn)`` for ``args`` (timed apart), then times ``repeats`` runs.

  Before timing, the compiled function runs once (first-run allocations) and then again until
  ``warmup_s`` seconds of runs have passed: on an H200 a millisecond kernel timed first in its
  process, after one warm-up run, took 1.14 ms, and 0.79-0.82 ms when timed after another
  kernel in a second process (benchmarks/README.md, "Fewer live registers"), as if the card's
  clocks were still rising.

  Returns compile_s, run_ms_median, run_ms_min, warmup_runs and the compiled output of the
  last run.
  """
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  warm, t0 = 0, time.perf_counter()
  while warm == 0 or time.perf_counter() - t0 < warmup_s:
    jax.block_until_ready(compiled(*args))
    warm += 1
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    out = compiled(*args)
    jax.block_until_ready(out)
    times.append(1e3 * (time.perf_counter() - t))
  return {"compile_s": compile_s, "run_ms_median": statistics.median(times),
          "run_ms_min": min(times), "warmup_runs": warm, "output": out}


def time_interleaved(programs, rounds: int = 5, repeats: int = 20,
                     warmup_s: float = 0.25) -> list[dict]:
  """Times several jitted programs in turn, so that a drift of the card's clocks or of its
  neighbours' load falls on all of them alike.

  ``programs``: (fn, args) pairs. Each is compiled (timed apart) and warmed up as in
  :func:`time_jitted`; then each of ``rounds`` rounds runs every program ``repeats`` times,
  the programs in an order rotated by one each round. One dict per program: compile_s,
  run_ms_median and run_ms_min over all its runs, round_ms_medians (one per round, in round
  order), and the output of its last run. On H100s a kernel's median over 20 runs of
  :func:`time_jitted` sat up to 23% above its least run (benchmarks/README.md), more than the
  options being compared differ.
  """
  compiled, out = [], []
  for fn, args in programs:
    t0 = time.perf_counter()
    c = jax.jit(fn).lower(*args).compile()
    compiled.append((c, args, time.perf_counter() - t0))
  for c, args, _ in compiled:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < warmup_s:
      jax.block_until_ready(c(*args))
  times = [[[] for _ in range(rounds)] for _ in programs]
  outputs = [None] * len(programs)
  n = len(programs)
  for r in range(rounds):
    for i in [(r + j) % n for j in range(n)]:
      c, args, _ = compiled[i]
      for _ in range(repeats):
        t = time.perf_counter()
        outputs[i] = c(*args)
        jax.block_until_ready(outputs[i])
        times[i][r].append(1e3 * (time.perf_counter() - t))
  for i, (_, _, compile_s) in enumerate(compiled):
    flat = [t for per in times[i] for t in per]
    out.append({"compile_s": compile_s, "run_ms_median": statistics.median(flat),
                "run_ms_min": min(flat),
                "round_ms_medians": [statistics.median(per) for per in times[i]],
                "output": outputs[i]})
  return out


def _bench_reward(obs, action, next_obs):
  # A quadratic reward keeps the benchmark independent of any task; the cost is the model's.
  return -jnp.sum(jnp.square(next_obs), -1) - 0.1 * jnp.sum(jnp.square(action), -1)


def _bench_termination(next_obs):
  return jnp.zeros(next_obs.shape[:-1])


def planner_case(problem: str = "walker2d", propagation: str = "ts1", particles: int = 20,
                 population: int = 500, elites: int = 50, iterations: int = 5,
                 horizon: int | None = None, delay: int = 4, max_delay: int = 16,
                 seeds: int = 1, hidden: tuple[int, ...] = (200, 200, 200, 200),
                 ensemble_size: int = 5, compute_dtype: str = "float32",
                 prepared: bool = False, plans_per_call: int = 1, **planner_options):
  """A planning problem with random weights: (fn, args, description).

  ``fn(*args)`` plans one action for each of ``seeds`` vmapped seeds (DATS prefix of ``delay``
  steps included); ``compute_dtype`` and ``planner_options`` (kernel, unroll, block_rows,
  num_warps, activations, swish, mma, half_chunks, stagger) are PlannerConfig fields.
  ``prepared``: the model's weights go to ``fn`` already prepared (``Planner.prepare``: elites
  picked and packed for the kernel once, as the trainer does once a trial) instead of being
  prepared in every plan.
  ``plans_per_call``: ``fn`` plans that many actions in a row in one device loop (a
  ``lax.scan``, the warm start carried from plan to plan, a fresh key each) and returns them
  stacked, [M, seeds, A] (the first as a single plan's), as a trial's step scan plans them:
  the host's dispatch and its wait for the result are paid once a call, not once a plan. A
  call's time over M is then the device's time a plan.
  """
  if plans_per_call < 1:
    raise ValueError(f"plans_per_call must be at least 1, got {plans_per_call}")
  spec = PLANNER_PROBLEMS[problem]
  s, a = spec["obs_size"], spec["action_size"]
  h = horizon or spec["horizon"]
  model = DynamicsModel(EnsembleConfig(ensemble_size, hidden,
                                       weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  cfg = PlannerConfig(horizon=h, population=population, elites=elites, iterations=iterations,
                      particles=particles, propagation=propagation, compute_dtype=compute_dtype,
                      **planner_options)
  planner = make_model_planner(cfg, model, _bench_reward, _bench_termination, a)
  keys = jax.random.split(jax.random.key(0), seeds)
  states = jax.vmap(model.init)(keys)
  pstates = jax.vmap(lambda _: planner.init())(jnp.arange(seeds))
  obs = jax.random.normal(jax.random.key(1), (seeds, s))
  pending = jax.random.uniform(jax.random.key(2), (seeds, max_delay, a), minval=-1, maxval=1)
  act = jax.vmap(planner.act, in_axes=(0, 0, 0, 0, 0, None))
  def fn(k, st, ps, o, p, n):
    if plans_per_call == 1:
      return act(jax.random.split(k, seeds), st, ps, o, p, n)[0]

    def one(ps, key):
      action, ps, _ = act(jax.random.split(key, seeds), st, ps, o, p, n)
      return ps, action
    # the first plan's key is a single plan's, so its action is a single plan's
    ks = jnp.concatenate([k[None], jax.random.split(jax.random.fold_in(k, 1),
                                                    plans_per_call - 1)])
    return jax.lax.scan(one, ps, ks)[1]
  if prepared:
    states = jax.jit(jax.vmap(planner.prepare))(states)
  args = (jax.random.key(3), states, pstates, obs, pending, jnp.int32(delay))
  chunking = {}
  if cfg.kernel == "wgmma-rollout":   # the chunk options the kernel resolves (None: its choice)
    from dats_jax.models import wgmma_rollout
    multiple = cfg.hidden_multiple or wgmma_rollout.CHUNK
    chunking = dict(zip(("half_chunks", "stagger"), wgmma_rollout.chunk_options(
        wgmma_rollout.padded_hidden(hidden, multiple), cfg.activations, cfg.mma == "overlap",
        cfg.half_chunks, cfg.stagger)))
    turns = bool(cfg.turns)
    if compute_dtype == "float8_e4m3fn":   # the fp8 kernel: whole chunks, staggered if asked
      from dats_jax.models import fp8_rollout
      chunking = {"half_chunks": False, "stagger": cfg.stagger is True}
      turns = fp8_rollout.takes_turns(chunking["stagger"], cfg.turns)
      chunking["state_columns"] = cfg.state_columns or fp8_rollout.default_state_columns(s)
      multiple = fp8_rollout.default_hidden_multiple(cfg.hidden_multiple, chunking["stagger"])
      q = particles // ensemble_size if particles % ensemble_size == 0 else 0
      chunking.update(
          carry_states=fp8_rollout.carries_state(cfg.carry_states is not False, s,
                                                 chunking["state_columns"]),
          candidate_actions=(cfg.candidate_actions is not False and q > 0
                             and fp8_rollout.candidate_layout_fits(q, cfg.block_rows)),
          early_draws=fp8_rollout.draws_early(fp8_early_draws(cfg.draws),
                                              chunking["stagger"]),
          paired_draws=cfg.paired_draws is not False, live_units=cfg.live_units is not False)
    chunking.update(hidden_multiple=multiple, draws=cfg.draws or "kernel",
                    cem_unroll=cfg.cem_unroll, prefix_rollout=cfg.prefix_rollout, turns=turns)
  info = {"problem": problem, "obs_size": s, "action_size": a, "horizon": h,
          "population": population, "elites": elites, "iterations": iterations,
          "particles": particles, "propagation": cfg.propagation, "delay": delay,
          "max_delay": max_delay, "min_delay": cfg.min_delay, "seeds": seeds,
          "prepared": prepared, "plans_per_call": plans_per_call,
          "ensemble": [ensemble_size, *hidden],
          "compute_dtype": compute_dtype, "kernel": cfg.kernel, "unroll": cfg.unroll,
          **({"block_rows": cfg.block_rows, "num_warps": cfg.num_warps}
             if cfg.kernel != "xla" else {}),
          **({"activations": cfg.activations, **chunking}
             if cfg.kernel == "wgmma-rollout" else {}),
          **({"swish": cfg.swish, "mma": cfg.mma} if cfg.kernel.startswith("wgmma") else {}),
          "model_evaluations": plans_per_call * seeds * particles
                               * (population * h * iterations + delay)}
  return fn, args, info


def planner_throughput(repeats: int = 10, matmul_precision: str | None = None,
                       **case) -> dict:
  """Milliseconds per planned action for :func:`planner_case` ``(**case)``: a call's time over
  its seeds and its ``plans_per_call`` (ms_per_call is the call's own).

  ``matmul_precision``: JAX's precision for float32 matmuls (None: the backend default;
  "highest": full float32).
  """
  fn, args, info = planner_case(**case)
  with jax.default_matmul_precision(matmul_precision):
    res = time_jitted(fn, *args, repeats=repeats)
  out = res.pop("output")
  actions = info["seeds"] * info["plans_per_call"]
  return {**info, "matmul_precision": matmul_precision or "default",
          "finite": bool(jnp.all(jnp.isfinite(out))), **res,
          "ms_per_action": res["run_ms_median"] / actions,
          "ms_per_call": res["run_ms_median"],
          "model_transitions_per_s": info["model_evaluations"] / (res["run_ms_median"] / 1e3)}


def kernel_gaps(events, calls: int = 1, top: int = 12) -> dict:
  """Where a device idles between kernels: each idle stretch charged to the kernel after it.

  ``events``: (name, start_ns, end_ns) of every kernel and copy on the device's streams, in
  any order, over ``calls`` traced calls. A stretch is the time from the latest end of all
  that began before a kernel to the kernel's start (overlapping kernels leave none). Returns
  gap_ms_per_call (the stretches' sum over ``calls``, the first kernel's start uncounted),
  and gaps_before: the ``top`` kernel names by the idle time before them, each with
  count_per_call, ms_per_call and max_us (its longest stretch). Between calls the host's
  dispatch and wait show up as idle before each call's first kernel.
  """
  per, edge, total = {}, None, 0.0
  for name, start, end in sorted(events, key=lambda e: e[1]):
    if edge is not None and start > edge:
      gap = (start - edge) / 1e6
      total += gap
      g = per.setdefault(name, [0, 0.0, 0.0])
      g[0] += 1
      g[1] += gap
      g[2] = max(g[2], gap)
    edge = end if edge is None else max(edge, end)
  ranked = sorted(per.items(), key=lambda kv: -kv[1][1])[:top]
  return {"gap_ms_per_call": total / calls,
          "gaps_before": [{"name": n[:120], "count_per_call": c / calls,
                           "ms_per_call": ms / calls, "max_us": 1e3 * mx}
                          for n, (c, ms, mx) in ranked]}


def profile_planner(calls: int = 3, top: int = 12, **case) -> dict:
  """What the device does during one plan: kernels launched, their busy time, the top ones.

  Traces ``calls`` runs of :func:`planner_case` ``(**case)`` with ``jax.profiler`` and reads
  the trace back (``jax.profiler.ProfileData``). On a GPU, kernel events come from the device
  plane's stream lines, with the idle time between them charged to the kernel after each
  stretch (:func:`kernel_gaps`); elsewhere only the wall time is reported.
  """
  import glob
  import tempfile
  from jax.profiler import ProfileData
  fn, args, info = planner_case(**case)
  compiled = jax.jit(fn).lower(*args).compile()
  jax.block_until_ready(compiled(*args))
  with tempfile.TemporaryDirectory() as d:
    jax.profiler.start_trace(d)
    t = time.perf_counter()
    for _ in range(calls):
      jax.block_until_ready(compiled(*args))
    wall_ms = 1e3 * (time.perf_counter() - t) / calls
    jax.profiler.stop_trace()
    data = ProfileData.from_file(glob.glob(f"{d}/**/*.xplane.pb", recursive=True)[0])
  kernels, lines, events = {}, [], []
  for plane in data.planes:
    if not plane.name.startswith("/device:GPU"):
      continue
    for line in plane.lines:
      lines.append(line.name)
      if not line.name.startswith("Stream"):
        continue
      for ev in line.events:
        k = kernels.setdefault(ev.name, [0, 0.0])
        k[0] += 1
        k[1] += ev.duration_ns / 1e6
        events.append((ev.name, ev.start_ns, ev.end_ns))
  busy = sum(v[1] for v in kernels.values()) / calls
  count = sum(v[0] for v in kernels.values()) / calls
  ranked = sorted(kernels.items(), key=lambda kv: -kv[1][1])[:top]
  return {**info, "wall_ms_per_call": wall_ms, "kernels_per_call": count,
          "kernel_busy_ms_per_call": busy,
          "idle_fraction": 1.0 - busy / wall_ms if kernels else None,
          "device_lines": sorted(set(lines)),
          **(kernel_gaps(events, calls, top) if events else {}),
          "top_kernels": [{"name": n[:120], "count_per_call": c / calls,
                           "ms_per_call": ms / calls} for n, (c, ms) in ranked]}


def model_training(batch_size: int = 32, data_size: int = 10_000, epochs: int = 5,
                   obs_size: int = 17, action_size: int = 6,
                   hidden: tuple[int, ...] = (200, 200, 200, 200), ensemble_size: int = 5,
                   repeats: int = 3, seeds: int = 1) -> dict:
  """Gradient steps and samples per second of one training call over ``data_size`` rows.

  ``seeds`` > 1 trains that many models at once, vmapped as the trainer does (each with its
  own initial parameters and its own copy of the buffer); the rates are then per seed.
  """
  cfg = EnsembleConfig(ensemble_size, hidden, batch_size=batch_size, epochs=epochs,
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
                       if len(hidden) == 4 else (1e-5,) * (len(hidden) + 1))
  model = DynamicsModel(cfg, obs_size, action_size)
  k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
  obs = jax.random.normal(k1, (data_size, obs_size))
  act = jax.random.uniform(k2, (data_size, action_size), minval=-1, maxval=1)
  nxt = obs + 0.1 * jnp.tanh(obs + jnp.sum(act, -1, keepdims=True))
  buf, _ = replay_add(replay_init(data_size, obs_size, action_size), obs, act, nxt)
  if seeds == 1:
    state = model.init(k3)
    train = lambda k, st, b: model._train(k, st, b)[1]["model/train_nll"]
  else:
    state = jax.lax.map(model.init, jax.random.split(k3, seeds))
    buf = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (seeds,) + x.shape), buf)
    train = lambda k, st, b: jax.vmap(model._train)(jax.random.split(k, seeds), st, b)[1][
        "model/train_nll"]
  res = time_jitted(train, jax.random.key(4), state, buf, repeats=repeats)
  res.pop("output")
  steps = epochs * math.ceil(data_size / batch_size)
  sec = res["run_ms_median"] / 1e3
  return {"seeds": seeds, "batch_size": batch_size, "data_size": data_size, "epochs": epochs,
          "obs_size": obs_size, "action_size": action_size,
          "ensemble": [ensemble_size, *hidden], **res, "grad_steps": steps,
          "grad_steps_per_s": steps / sec, "samples_per_s": steps * batch_size / sec,
          "member_samples_per_s": steps * batch_size * ensemble_size / sec}


def env_stepping(env: str = "pendulum-mbbl", num_envs: int = 1, steps: int = 200,
                 repeats: int = 3, **options) -> dict:
  """Milliseconds per environment step of ``num_envs`` vmapped copies of task ``env``.

  One jitted call runs ``steps`` steps of uniform random actions in a ``lax.scan`` (the shape
  of a trial's rollout, without the planner), so ``ms_per_step`` is what the plant alone adds
  to every planned action. ``options`` go to ``envs.make`` (e.g. ``contacts="brax"``).
  """
  from dats_jax import envs
  task = envs.make(env, **options)
  a = task.action_size

  def rollout(key):
    k0, k1 = jax.random.split(key)
    state = jax.vmap(task.reset)(jax.random.split(k0, num_envs))
    actions = jax.random.uniform(k1, (steps, num_envs, a), minval=-1.0, maxval=1.0)
    final, rewards = jax.lax.scan(
        lambda st, act: (lambda nx: (nx, nx.reward))(jax.vmap(task.step)(st, act)),
        state, actions)
    return jnp.sum(rewards), final.obs

  res = time_jitted(rollout, jax.random.key(0), repeats=repeats)
  total, obs = res.pop("output")
  return {"env": env, "options": options, "num_envs": num_envs, "steps": steps,
          "obs_size": int(obs.shape[-1]),
          "action_size": a, "finite": bool(jnp.isfinite(total)), "reward_sum": float(total),
          **res,
          "ms_per_step": res["run_ms_median"] / steps,
          "env_steps_per_s": num_envs * steps / (res["run_ms_median"] / 1e3)}


class TrainedModel(NamedTuple):
  """:func:`trained_model`'s result."""
  model: DynamicsModel
  state: object            # its ModelState, trained
  obs: jax.Array           # [N, S] the observations its training steps started from
  task: object             # the task (reward_fn, termination_fn)
  heldout_rel_mse: float   # the members' mean squared error on held-out transitions over the
                           # targets' variance there (0: perfect; about 1: no better than
                           # their mean)


def trained_model(task: str = "walker2d-mbbl", transitions: int = 10_000, envs: int = 50,
                  epochs: int = 20, hidden: tuple[int, ...] = (200, 200, 200, 200),
                  seed: int = 0) -> TrainedModel:
  """The paper's ensemble fitted to ``task``'s random-action transitions, for checks whose
  outcome depends on what a model has learned (a fresh model's means are about 0.005, so
  planning with it is nearly blind to the model's precision).

  ``envs`` copies of the task, reset from their own keys, each take ``transitions / envs``
  steps of uniform actions in [-1, 1] (restarted where the task ends them); the ensemble
  (the paper's weight decays, batch 32) trains ``epochs`` epochs on them, and is scored on as many
  steps of ``envs / 10`` (at least 1) more copies, from other keys.
  """
  from dats_jax import envs as tasks
  env = tasks.make(task)
  s, a = env.observation_size, env.action_size
  steps = max(transitions // envs, 1)
  k_reset, k_act, k_train, k_init = jax.random.split(jax.random.key(seed), 4)

  @functools.partial(jax.jit, static_argnums=2)
  def collect(k_reset, k_act, envs):
    first = jax.vmap(env.reset)(jax.random.split(k_reset, envs))

    def step(st, xs):
      key, k_new = xs
      act = jax.random.uniform(key, (envs, a), minval=-1.0, maxval=1.0)
      nxt = jax.vmap(env.step)(st, act)
      fresh = jax.vmap(env.reset)(jax.random.split(k_new, envs))
      done = nxt.done > 0
      restart = jax.tree_util.tree_map(
          lambda n, f: jnp.where(done.reshape(done.shape + (1,) * (n.ndim - 1)), f, n),
          nxt, fresh)
      return restart, (st.obs, act, nxt.obs)
    keys = jax.random.split(k_act, (2, steps))
    _, (o, u, n) = jax.lax.scan(step, first, (keys[0], keys[1]))
    return o.reshape(-1, s), u.reshape(-1, a), n.reshape(-1, s)

  obs, act, nxt = collect(k_reset, k_act, envs)
  paper = EnsembleConfig().weight_decays          # the paper's, for 4 hidden layers
  decays = tuple(paper[min(i, 3)] for i in range(len(hidden))) + paper[-1:]
  model = DynamicsModel(EnsembleConfig(5, hidden, weight_decays=decays, epochs=epochs), s, a)
  buffer, _ = replay_add(replay_init(obs.shape[0], s, a), obs, act, nxt)
  state, _ = model.train(k_train, model.init(k_init), buffer)
  o, u, n = collect(jax.random.fold_in(k_reset, 1), jax.random.fold_in(k_act, 1),
                    max(envs // 10, 1))
  y = model.targets(o, n)
  x = model.inputs(o, u)
  mean, _ = model.apply(state.params, state.normalizer,
                        jnp.broadcast_to(x, (model.config.ensemble_size, *x.shape)))
  rel = jnp.mean(jnp.square(mean - y)) / jnp.mean(jnp.square(y - jnp.mean(y, 0)))
  return TrainedModel(model, state, obs, env, float(rel))


def _target_error(model, mstate, pool, compute_dtype: str, rows: int = 1024) -> dict:
  """How big the model's predicted targets are at the check's start states (``pool``, or
  standard normal states) and uniform actions, and their largest error with the XLA layers
  on ``compute_dtype`` operands (float32 matmuls at full precision the reference)."""
  k_obs, k_act = jax.random.split(jax.random.key(7))
  e, s, a = model.config.ensemble_size, model.obs_size, model.action_size
  obs = (jax.random.normal(k_obs, (rows, s)) if pool is None else
         pool[jax.random.randint(k_obs, (rows,), 0, pool.shape[0])])
  x = model.inputs(obs, jax.random.uniform(k_act, (rows, a), minval=-1.0, maxval=1.0))
  x = jnp.broadcast_to(x, (e, *x.shape))
  with jax.default_matmul_precision("highest"):
    mean, _ = model.apply(mstate.params, mstate.normalizer, x)
    low, _ = model.apply(mstate.params, mstate.normalizer, x, compute_dtype)
  return {"target_mean_abs": float(jnp.mean(jnp.abs(mean))),
          "target_max_abs_error": float(jnp.max(jnp.abs(low - mean))),
          "target_mean_abs_error": float(jnp.mean(jnp.abs(low - mean)))}


def precision_check(problem: str = "walker2d", propagation: str = "ts1", particles: int = 20,
                    compute_dtype: str = "bfloat16", cases: int = 8, delay: int = 4,
                    population: int = 500, elites: int = 50, iterations: int = 5,
                    hidden: tuple[int, ...] = (200, 200, 200, 200), trained=None,
                    blind: bool = False, **planner_options) -> dict:
  """Does planning with ``compute_dtype`` matmuls choose as good plans as full float32?

  For ``cases`` random states, plans with full-float32 matmuls (the reference, "highest") and
  with ``compute_dtype``, from the same key; then scores both plans and a second reference plan
  (another key) with the float32 model on the same particles. Reports the action difference
  and the return gap (relative, and absolute beside the returns' mean magnitude), next to the
  gap between two float32 plans (CEM's own spread).
  ``planner_options`` (e.g. kernel="fused") apply to the reduced-precision planner only.

  ``trained``: None plans with a fresh model (random weights, ``problem``'s sizes) and a
  quadratic reward; or what :func:`trained_model` returns, whose model is planned with, whose
  task gives the reward and termination, and whose observations give the start states (the
  horizon stays ``problem``'s). Also reported: the mean magnitude of the model's predicted
  targets at the start states, and their largest error with ``compute_dtype`` (over the
  start states and uniform actions, float32 as reference).

  ``blind``: a control, that the check can see a worse model at all: each state is also
  planned in float32 from the first key by a fresh model (untrained weights) and scored
  likewise (return_blind; mean_return_abs_gap_blind). Meaningful with ``trained``.
  """
  from dats_jax.planning import rollout_candidates, rollout_prefix
  spec = PLANNER_PROBLEMS[problem]
  s, a, h = spec["obs_size"], spec["action_size"], spec["horizon"]
  reward, termination = _bench_reward, _bench_termination
  if trained is None:
    model = DynamicsModel(EnsembleConfig(5, hidden, weight_decays=(0.0,) * (len(hidden) + 1)),
                          s, a)
    mstate = model.init(jax.random.key(0))
    pool = None
  else:
    model, mstate, pool = trained.model, trained.state, trained.obs
    if (model.obs_size, model.action_size) != (s, a):
      raise ValueError(f"the trained model's sizes ({model.obs_size}, {model.action_size}) are "
                       f"not problem {problem!r}'s ({s}, {a})")
    reward, termination = trained.task.reward_fn, trained.task.termination_fn
  base = dict(horizon=h, population=population, elites=elites, iterations=iterations,
              particles=particles, propagation=propagation)
  ref_prop = make_model_propagator(model, propagation)
  ref = make_planner(PlannerConfig(**base), ref_prop, reward, termination, a)
  low = make_model_planner(PlannerConfig(**base, compute_dtype=compute_dtype, **planner_options),
                           model, reward, termination, a)

  def plan_of(action, state):
    return jnp.concatenate([action[None], state.mean[:-1]], 0)

  def score(key, obs, pending, plans):
    x, pre, alive = rollout_prefix(key, ref_prop, reward, termination, mstate, obs, pending,
                                   delay, 200)
    ret = rollout_candidates(jax.random.fold_in(key, 1), ref_prop, reward, termination, mstate,
                             x, alive, plans, jnp.ones(h))
    return jnp.mean(pre[None] + ret, axis=1)

  @jax.jit
  def one(key):
    k_obs, k_pend, k_plan, k_plan2, k_score = jax.random.split(key, 5)
    obs = (jax.random.normal(k_obs, (s,)) if pool is None else
           pool[jax.random.randint(k_obs, (), 0, pool.shape[0])])
    pending = jax.random.uniform(k_pend, (delay, a), minval=-1, maxval=1)
    a_ref, st_ref, _ = ref.act(k_plan, mstate, ref.init(), obs, pending, delay)
    a_low, st_low, _ = low.act(k_plan, mstate, low.init(), obs, pending, delay)
    a_ref2, st_ref2, _ = ref.act(k_plan2, mstate, ref.init(), obs, pending, delay)
    plans = [plan_of(a_ref, st_ref), plan_of(a_low, st_low), plan_of(a_ref2, st_ref2)]
    if blind:
      a_b, st_b, _ = ref.act(k_plan, model.init(jax.random.key(5)), ref.init(), obs, pending,
                             delay)
      plans.append(plan_of(a_b, st_b))
    r = score(k_score, obs, pending, jnp.stack(plans))
    return a_ref, a_low, a_ref2, r

  rows = []
  with jax.default_matmul_precision("highest"):
    for i in range(cases):
      a_ref, a_low, a_ref2, r = (np.asarray(x) for x in one(jax.random.key(100 + i)))
      rows.append(dict(action_diff=float(np.max(np.abs(a_low - a_ref))),
                       action_diff_ref=float(np.max(np.abs(a_ref2 - a_ref))),
                       return_ref=float(r[0]), return_low=float(r[1]), return_ref2=float(r[2]),
                       **({"return_blind": float(r[3])} if blind else {})))
  rel = lambda x, y: abs(x - y) / max(abs(x), 1e-9)
  gap = lambda other: float(np.mean([abs(r["return_ref"] - r[other]) for r in rows]))  # noqa: E731
  return {"problem": problem, "propagation": propagation, "particles": particles,
          "compute_dtype": compute_dtype, **planner_options,
          "model": "fresh" if trained is None else f"trained on {type(trained.task).__name__}",
          **({} if trained is None else {"model_heldout_rel_mse": trained.heldout_rel_mse}),
          **_target_error(model, mstate, pool, compute_dtype), "cases": rows,
          "max_action_diff": max(r["action_diff"] for r in rows),
          "max_action_diff_float32_vs_float32": max(r["action_diff_ref"] for r in rows),
          "mean_return_rel_gap": float(np.mean([rel(r["return_ref"], r["return_low"])
                                                for r in rows])),
          "mean_return_rel_gap_float32_vs_float32": float(np.mean(
              [rel(r["return_ref"], r["return_ref2"]) for r in rows])),
          # returns near 0 (a trained task's often are) blow the relative gaps up: the gaps
          # themselves, beside the returns' mean magnitude
          "mean_return_abs_gap": gap("return_low"),
          "mean_return_abs_gap_float32_vs_float32": gap("return_ref2"),
          "mean_abs_return": float(np.mean([abs(r["return_ref"]) for r in rows])),
          **({"mean_return_abs_gap_blind": gap("return_blind")} if blind else {})}
