"""Timing of the planner and the model trainer, compile time apart from run time.

Functions here return plain dicts (no printing); ``benchmarks/*.py`` and ``dats-jax bench``
write them as JSON together with :func:`environment` (device, versions, commit, date).
"""

from __future__ import annotations

import datetime
import math
import os
import platform
import statistics
import subprocess
import time
from importlib import metadata

import jax
import jax.numpy as jnp

from dats_jax.models import DynamicsModel, EnsembleConfig, replay_add, replay_init
from dats_jax.planning import PlannerConfig, make_model_propagator, make_planner

# The paper's planning problems (facts.md): planning horizon, state and action sizes.
PLANNER_PROBLEMS = {
    "pendulum": dict(obs_size=3, action_size=1, horizon=50),
    "walker2d": dict(obs_size=17, action_size=6, horizon=30),
}


def environment() -> dict:
  """Device, library versions, commit and date for a benchmark record."""
  def version(pkg):
    try:
      return metadata.version(pkg)
    except metadata.PackageNotFoundError:
      return None
  commit = os.environ.get("DATS_COMMIT")  # set by scripts run where there is no .git
  try:
    commit = commit or subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True, check=False, timeout=10).stdout.strip() or None
  except (OSError, subprocess.SubprocessError):
    commit = None
  dev = jax.devices()[0]
  return {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
          "device_count": jax.device_count(), "python": platform.python_version(),
          "jax": jax.__version__, "jaxlib": version("jaxlib"), "flax": version("flax"),
          "optax": version("optax"), "dats_jax": version("dats-jax"), "commit": commit,
          "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")}


def time_jitted(fn, *args, repeats: int = 10) -> dict:
  """Compiles ``jax.jit(fn)`` for ``args`` (timed apart), then times ``repeats`` runs.

  Returns compile_s, run_ms_median, run_ms_min and the compiled output of the last run.
  """
  t0 = time.perf_counter()
  compiled = jax.jit(fn).lower(*args).compile()
  compile_s = time.perf_counter() - t0
  jax.block_until_ready(compiled(*args))  # warm-up: first-run allocations
  times = []
  for _ in range(repeats):
    t = time.perf_counter()
    out = compiled(*args)
    jax.block_until_ready(out)
    times.append(1e3 * (time.perf_counter() - t))
  return {"compile_s": compile_s, "run_ms_median": statistics.median(times),
          "run_ms_min": min(times), "output": out}


def planner_throughput(problem: str = "walker2d", propagation: str = "ts1", particles: int = 20,
                       population: int = 500, elites: int = 50, iterations: int = 5,
                       horizon: int | None = None, delay: int = 4, max_delay: int = 16,
                       seeds: int = 1, hidden: tuple[int, ...] = (200, 200, 200, 200),
                       ensemble_size: int = 5, repeats: int = 10) -> dict:
  """Milliseconds per planned action (DATS prefix of ``delay`` steps included)."""
  spec = PLANNER_PROBLEMS[problem]
  s, a = spec["obs_size"], spec["action_size"]
  h = horizon or spec["horizon"]
  model = DynamicsModel(EnsembleConfig(ensemble_size, hidden,
                                       weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  cfg = PlannerConfig(horizon=h, population=population, elites=elites, iterations=iterations,
                      particles=particles, propagation=propagation)
  # Quadratic reward keeps the benchmark independent of any task; the cost is the model's.
  reward_fn = lambda o, act, n: -jnp.sum(jnp.square(n), -1) - 0.1 * jnp.sum(jnp.square(act), -1)
  term_fn = lambda n: jnp.zeros(n.shape[:-1])
  planner = make_planner(cfg, make_model_propagator(model, propagation), reward_fn, term_fn, a)
  keys = jax.random.split(jax.random.key(0), seeds)
  states = jax.vmap(model.init)(keys)
  pstates = jax.vmap(lambda _: planner.init())(jnp.arange(seeds))
  obs = jax.random.normal(jax.random.key(1), (seeds, s))
  pending = jax.random.uniform(jax.random.key(2), (seeds, max_delay, a), minval=-1, maxval=1)
  act = jax.vmap(planner.act, in_axes=(0, 0, 0, 0, 0, None))
  fn = lambda k, st, ps, o, p, n: act(jax.random.split(k, seeds), st, ps, o, p, n)[0]
  res = time_jitted(fn, jax.random.key(3), states, pstates, obs, pending, jnp.int32(delay),
                    repeats=repeats)
  out = res.pop("output")
  evals = seeds * particles * (population * h * iterations + delay)
  return {"problem": problem, "obs_size": s, "action_size": a, "horizon": h,
          "population": population, "elites": elites, "iterations": iterations,
          "particles": particles, "propagation": propagation, "delay": delay,
          "max_delay": max_delay, "seeds": seeds, "ensemble": [ensemble_size, *hidden],
          "finite": bool(jnp.all(jnp.isfinite(out))), **res,
          "ms_per_action": res["run_ms_median"] / seeds if seeds > 1 else res["run_ms_median"],
          "ms_per_call": res["run_ms_median"],
          "model_transitions_per_s": evals / (res["run_ms_median"] / 1e3)}


def model_training(batch_size: int = 32, data_size: int = 10_000, epochs: int = 5,
                   obs_size: int = 17, action_size: int = 6,
                   hidden: tuple[int, ...] = (200, 200, 200, 200), ensemble_size: int = 5,
                   repeats: int = 3) -> dict:
  """Gradient steps and samples per second of one training call over ``data_size`` rows."""
  cfg = EnsembleConfig(ensemble_size, hidden, batch_size=batch_size, epochs=epochs,
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4)
                       if len(hidden) == 4 else (1e-5,) * (len(hidden) + 1))
  model = DynamicsModel(cfg, obs_size, action_size)
  k1, k2, k3 = jax.random.split(jax.random.key(0), 3)
  obs = jax.random.normal(k1, (data_size, obs_size))
  act = jax.random.uniform(k2, (data_size, action_size), minval=-1, maxval=1)
  nxt = obs + 0.1 * jnp.tanh(obs + jnp.sum(act, -1, keepdims=True))
  buf, _ = replay_add(replay_init(data_size, obs_size, action_size), obs, act, nxt)
  state = model.init(k3)
  res = time_jitted(lambda k, st, b: model._train(k, st, b)[1]["model/train_nll"],
                    jax.random.key(4), state, buf, repeats=repeats)
  res.pop("output")
  steps = epochs * math.ceil(data_size / batch_size)
  sec = res["run_ms_median"] / 1e3
  return {"batch_size": batch_size, "data_size": data_size, "epochs": epochs,
          "obs_size": obs_size, "action_size": action_size,
          "ensemble": [ensemble_size, *hidden], **res, "grad_steps": steps,
          "grad_steps_per_s": steps / sec, "samples_per_s": steps * batch_size / sec,
          "member_samples_per_s": steps * batch_size * ensemble_size / sec}
