"""The outer loop of delay-aware MBRL (Algorithm 1/2 of the paper), seeds as a vmapped axis.

Trial 0 runs uniform random actions; every later trial trains the ensemble on all data, resets
the task and its pending buffer (to the initial actions), rolls out T steps with the planner in
one jitted ``lax.scan`` (carry: env state with its delay buffer, planner warm start, key) and
appends the recorded transitions to the replay buffer. All seeds run in one computation.

Keys are derived as ``fold_in(seed_key, trial)``, so a run resumed from a checkpoint after trial
k continues exactly as the uninterrupted run would (bit for bit on the CPU).

    exp = Experiment(TrainConfig(env="pendulum", delay=4, seeds=3))
    state = exp.init()
    while state.trial <= exp.config.trials:
      state, metrics = exp.run_trial(state)   # metrics: eval/..., model/..., plan/..., time/...

A delay sweep (the paper's Fig. 5 for DATS) runs ``seeds`` runs at each delay in one computation:
``TrainConfig(delays=(1, 2, 4, 8, 16), seeds=10)`` vmaps 50 runs (delay is a traced number, the
pending buffer is sized for the largest), and ``metrics_at_delay(metrics, config, 4)`` picks the
runs at n = 4 out of a trial's metrics.

No printing and no files other than the checkpoints that are asked for.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import os
import time
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import serialization

from dats_jax import envs
from dats_jax.agents import MODEL_FREE_ALGOS, augmented_task_fns, variant
from dats_jax.config import (OBS_DELAY_ALGOS, SWEEP_ALGOS, TrainConfig,
                             metrics_at_delay)
from dats_jax.delay import DelayedEnv
from dats_jax.models import (DynamicsModel, ModelState, ReplayBuffer, replay_add, replay_init,
                             save_model)
from dats_jax.planning import make_model_planner
from dats_jax.sharding import gather, make_seed_mesh, shard_seeds
from dats_jax.writer import BackgroundWriter, overlap_by_default

CHECKPOINT_FORMAT = "dats-jax-checkpoint"
def trial_metrics(trial: int, returns: np.ndarray, buffers: ReplayBuffer, delays,
                  env_steps: int, rollout_s: float, steps_per_trial: int,
                  train_s: float = 0.0) -> dict:
  """The metrics every kind of experiment reports for a trial (eval/, train/, time/)."""
  d_host = gather(delays)
  return {
      "eval/return_mean": float(returns.mean()), "eval/return_std": float(returns.std()),
      "eval/returns": returns.tolist(), "eval/random": trial == 0,
      "train/transitions": int(gather(buffers.size)[0]), "train/env_steps": env_steps,
      "train/delay": int(d_host[0]) if np.all(d_host == d_host[0]) else d_host.tolist(),
      "time/train_s": train_s, "time/rollout_s": rollout_s,
      "time/ms_per_action": 1e3 * rollout_s / steps_per_trial,
  }


def _filled_rows(buffer: ReplayBuffer) -> dict:
  """The buffer as host arrays cut to its longest seed's filled rows: rows past a seed's size
  were never written (a buffer that wrapped around is full, and kept whole)."""
  host = {k: gather(v) for k, v in buffer._asdict().items()}
  rows = max(int(np.max(host["size"])), 1)
  for k in ("obs", "action", "next_obs"):
    host[k] = host[k][:, :rows]
  return host


class RunState(NamedTuple):
  """What a run carries between trials; every array has a leading [runs] axis (the seeds, times
  the delays of a sweep)."""

  seed_keys: jax.Array
  model: ModelState
  buffer: ReplayBuffer
  trial: int                 # the next trial to run (0 = the random trial)
  history: tuple = ()        # per-trial metrics dicts (plain Python numbers)


class Trajectory(NamedTuple):
  obs: jax.Array        # [T, S_model]
  action: jax.Array     # [T, A]
  next_obs: jax.Array   # [T, S_model]
  mask: jax.Array       # [T] bool: steps before termination
  reward: jax.Array     # [T] rewards, zero after termination


class Experiment:
  """Static structure of one run: task, delay wrapper, model, planner and jitted steps.

  Args:
    config: the run.
    devices: shard the seeds axis over this many local devices (``"all"``: every device of
      every process, after ``jax.distributed.initialize`` on several hosts). The seed count
      must be a multiple of the device count. ``None``: no sharding (one device).
  """

  def __init__(self, config: TrainConfig, devices: int | str | None = None):
    self.config = config
    self.mesh = make_seed_mesh(devices, config.runs)
    self.variant = variant(config.algo)
    self.task = envs.make(config.env, **config.env_options)
    self.T = config.episode_length or self.task.episode_length
    self.max_delay = (max(config.run_delays) if config.max_delay is None
                      else config.max_delay)
    self.env = DelayedEnv(self.task, config.delay, max_delay=self.max_delay,
                          initial_actions=config.initial_actions, observe=self.variant.observe,
                          obs_delay=config.obs_delay)
    s_model = self.env.observation_size
    a = self.task.action_size
    self.model = DynamicsModel(config.ensemble, s_model, a)
    if self.variant.name == "wpets":
      # x = (s_{t-k}, a_{t-k} .. a_{t-1}, pending): its first action ran at the seen state.
      fns = augmented_task_fns(self.task, config.delay + config.obs_delay)
    else:
      fns = self.task.reward_fn, self.task.termination_fn
    self.plan_reward_fn, self.plan_termination_fn = fns   # what the planner scores with
    pcfg = dataclasses.replace(config.planner, delay_aware=self.variant.delay_aware)
    self.planner = make_model_planner(pcfg, self.model, *fns, a)   # any delay (evaluate)
    # The config's own trials plan at delays of at least min(run_delays) (+ the observation
    # delay): their planner rolls that many prefix steps in a fixed-length scan (the rest, if
    # any, in a traced-length loop), and with a horizon that counts the pending steps, no
    # candidate's score counts its last that many steps, so it leaves them out (None: no
    # such bound; the trials then plan with evaluate's program).
    low = min(min(config.run_delays) + config.obs_delay, pcfg.horizon - 1)
    bounded = pcfg.delay_aware and low > 0 and self.variant.observe != "augmented"
    self._run_planner = make_model_planner(dataclasses.replace(pcfg, min_delay=low),
                                           self.model, *fns, a) if bounded else None
    self.capacity = (config.trials + 1) * self.T
    self._rollout = jax.jit(self._rollout_runs, static_argnums=(3, 4))
    self._train = jax.jit(jax.vmap(self.model._train))
    self._add = jax.jit(jax.vmap(replay_add))

  def _rollout_runs(self, keys, model_states, delays, random_actions: bool,
                    own_delays: bool = False):
    """:meth:`_rollout_one` of every run ([runs] keys, models and delays)."""
    one = functools.partial(self._rollout_one, random_actions=random_actions,
                            own_delays=own_delays)
    return jax.vmap(one)(keys, model_states, delays)

  # ------------------------------------------------------------------ one seed, pure
  def _rollout_one(self, key, model_state, delay, random_actions: bool,
                   own_delays: bool = False):
    """One trial of T steps. Returns (Trajectory, plan metrics averaged over steps).

    ``own_delays``: ``delay`` is one of the config's run delays, so the planner bounded by
    their smallest (``PlannerConfig.min_delay``) may plan: the same plans, a fixed-length
    prefix loop and none of the steps no such delay scores.

    With an observation delay k the planner gets what the agent has at t: s_{t-k}, the k
    actions executed since then followed by the pending buffer, and the delay k + n. DATS
    records the plant's transitions (s_t, executed a_t, s_{t+1}), which it can line up once
    the observations have arrived (all of them have by the end of the trial, when the model
    is trained); the delay-blind agent records what it saw at t and t + 1 with its choice.
    """
    env, a_size = self.env, self.task.action_size
    planner = self._run_planner if own_delays else self.planner
    key_reset, key_steps = jax.random.split(key)
    s0 = env.reset(key_reset, delay=delay)
    aug = self.variant.observe == "augmented"
    realign = self.variant.delay_aware and not aug   # record the plant's transitions
    # the model is fixed for the trial: its weights are packed for the planner's kernel once
    # here, not in every step's plan
    params = None if random_actions else planner.prepare(model_state)

    def body(carry, k):
      s, ps, alive = carry
      if random_actions:
        a = jax.random.uniform(k, (a_size,), minval=-1.0, maxval=1.0)
        metrics = {"plan/predicted_return": jnp.zeros(())}
      else:
        if aug:
          obs, pending, n = s.obs, jnp.zeros((0, a_size)), jnp.zeros((), jnp.int32)
        else:
          obs, pending, n = env.plan_inputs(s)
        a, ps, metrics = planner.act(k, params, ps, obs, pending, n)
        metrics = {"plan/predicted_return": metrics["plan/predicted_return"]}
      nxt = env.step(s, a)
      rec_act = nxt.info["executed_action"] if self.variant.record_executed else a
      before = s.info["true_obs"] if realign else s.obs
      after = nxt.info["true_obs"] if realign else nxt.obs
      out = Trajectory(before, rec_act, after, alive > 0, nxt.reward * alive)
      return (nxt, ps, alive * (1.0 - nxt.done)), (out, metrics)

    carry = (s0, planner.init(), jnp.ones(()))
    _, (traj, metrics) = jax.lax.scan(body, carry, jax.random.split(key_steps, self.T))
    return traj, jax.tree_util.tree_map(jnp.mean, metrics)

  # ------------------------------------------------------------------ host-side loop
  def _init_learner(self, key):
    """The learner of one seed (here the ensemble); subclasses learn something else."""
    return self.model.init(key)

  def _next_obs_size(self) -> int | None:
    """Width of the replay buffer's next_obs rows (None: the observation's)."""
    return None

  def init(self) -> RunState:
    cfg = self.config
    seed_keys = jax.random.split(jax.random.key(cfg.seed), cfg.runs)
    learner_keys = jax.vmap(lambda k: jax.random.fold_in(k, 2**31 - 1))(seed_keys)
    # One seed's init, looped over the seeds: the same numbers as vmapping it, but vmapping
    # the random draws compiled in 11.6 s against 3.1 (paper ensemble, 10 seeds, 2-core CPU).
    learners = jax.lax.map(self._init_learner, learner_keys)
    s, a, n = self.env.observation_size, self.task.action_size, self._next_obs_size()
    buffers = jax.vmap(lambda _: replay_init(self.capacity, s, a, n))(jnp.arange(cfg.runs))
    return self.place(RunState(seed_keys, learners, buffers, 0, ()))

  def place(self, state: RunState) -> RunState:
    """Puts every per-seed array on the mesh, split along its leading seeds axis."""
    if self.mesh is None:
      return state
    arrays = (state.seed_keys, state.model, state.buffer)
    placed = jax.tree_util.tree_map(lambda x: shard_seeds(x, self.mesh), arrays)
    return RunState(*placed, state.trial, state.history)

  # ------------------------------------------------------------------ compiling ahead
  def _ahead_thunks(self, state: RunState) -> dict[str, Callable[[], Any]]:
    """What the next learning trial compiles, by the name ``run_trial`` waits on: the
    ensemble's training step and the planning rollout, lowered for ``state``'s shapes."""
    key_train, key_roll = self._trial_keys(state, max(state.trial, 1))
    delays = self._delays(None)
    return {"train": lambda: self._train.lower(key_train, state.model, state.buffer).compile(),
            "plan": lambda: self._rollout.lower(key_roll, state.model, delays, False,
                                                self._run_planner is not None).compile()}

  def compile_ahead(self, state: RunState) -> dict[str, Future]:
    """Starts compiling the next learning trial's programs on background threads, each on
    its own, while the caller goes on (trial 0's random actions, other compiles).

    Compiling is most of a GPU run's first learning trial (the training step and the
    planner, one after the other otherwise); jax keeps what these threads compile, so the
    trial's own calls find it. ``run_trial`` waits for a program before calling it and
    raises there what its compile raised; a process that exits meanwhile (Ctrl-C) waits for
    the compiles in flight. Returns the futures by program ("train", "plan"; a model-free
    run: "trial"), none when no learning trial is left.
    """
    if max(state.trial, 1) > self.config.trials:
      return {}
    thunks = self._ahead_thunks(state)
    pool = ThreadPoolExecutor(len(thunks), thread_name_prefix="dats-jax-compile")
    self._ahead = {name: pool.submit(fn) for name, fn in thunks.items()}
    pool.shutdown(wait=False)
    return dict(self._ahead)

  def _await_ahead(self, name: str) -> None:
    """Waits for ``compile_ahead``'s program ``name`` (if one was started), once."""
    future: Future | None = getattr(self, "_ahead", {}).pop(name, None)
    if future is not None:
      future.result()

  def _delays(self, delay) -> jax.Array:
    """[runs] int32 delays from a scalar or a per-run sequence (None: the config's)."""
    d = np.broadcast_to(np.asarray(self.config.run_delays if delay is None else delay,
                                   np.int32), (self.config.runs,))
    if d.min() < 0 or d.max() > self.max_delay:
      raise ValueError(f"delays must be in [0, max_delay={self.max_delay}], got {d.tolist()}")
    d = jnp.asarray(d)
    return d if self.mesh is None else shard_seeds(d, self.mesh)

  def _trial_keys(self, state: RunState, trial: int):
    keys = jax.vmap(lambda k: jax.random.fold_in(k, trial))(state.seed_keys)
    return jax.vmap(lambda k: jax.random.split(k, 2))(keys).transpose(1, 0)

  def run_trial(self, state: RunState, delay=None):
    """Runs trial ``state.trial`` (0: random actions) and returns (state, metrics).

    ``delay``: the config's by default (one per run for a sweep), or any n <= max_delay, or
    one per run ([runs]).
    """
    delays = self._delays(delay)
    trial = state.trial
    key_train, key_roll = self._trial_keys(state, trial)
    metrics: dict[str, Any] = {"trial": trial, "train/trial": trial}
    model = state.model
    t0 = time.perf_counter()
    if trial > 0:
      self._await_ahead("train")
      model, mm = self._train(key_train, model, state.buffer)
      jax.block_until_ready(model)
      metrics.update({k: float(np.mean(gather(v))) for k, v in mm.items() if np.ndim(v) == 1})
    t1 = time.perf_counter()
    if trial > 0:
      self._await_ahead("plan")
    # the config's delays plan with the planner bounded by their smallest, if any (otherwise
    # the same program as evaluate's)
    own = delay is None and self._run_planner is not None
    traj, pm = self._rollout(key_roll, model, delays, trial == 0, own)
    returns = gather(jnp.sum(traj.reward, axis=1))
    t2 = time.perf_counter()
    # T rows per seed; the buffer holds (trials + 1) * T, so no row is ever overwritten.
    buffers, dropped = self._add(state.buffer, traj.obs, traj.action, traj.next_obs, traj.mask)
    metrics.update(trial_metrics(trial, returns, buffers, delays, (trial + 1) * self.T,
                                 t2 - t1, self.T, train_s=t1 - t0))
    metrics.update({
        "plan/predicted_return": float(np.mean(gather(pm["plan/predicted_return"]))),
        "train/dropped_nonfinite": int(np.sum(gather(dropped))),
    })
    new = RunState(state.seed_keys, model, buffers, trial + 1, state.history + (metrics,))
    return new, metrics

  def evaluate(self, state: RunState, delay: int, trial_tag: int = 10**6):
    """Planning returns [runs] at ``delay`` with the current models, no training, no data."""
    key_roll = self._trial_keys(state, trial_tag + int(delay))[1]
    traj, _ = self._rollout(key_roll, state.model, self._delays(delay), False, False)
    return gather(jnp.sum(traj.reward, axis=1))

  # ------------------------------------------------------------------ checkpoints
  def save_checkpoint(self, path: str | os.PathLike, state: RunState) -> None:
    """Model, optimiser state, replay buffer, keys, trial counter and history, atomically.

    Only the buffer's filled rows are written (the capacity is for the whole run), so a
    checkpoint grows with the data; loading pads them back to the capacity.
    """
    payload = {
        "format": CHECKPOINT_FORMAT, "version": 1,
        "config": json.dumps(self.config.to_dict()), "trial": state.trial,
        "history": json.dumps(list(state.history)),
        "seed_keys": gather(jax.random.key_data(state.seed_keys)),
        "model": jax.tree_util.tree_map(gather, serialization.to_state_dict(state.model)),
        "buffer": _filled_rows(state.buffer),
    }
    tmp = f"{os.fspath(path)}.tmp"
    with open(tmp, "wb") as f:
      f.write(serialization.msgpack_serialize(payload))
    os.replace(tmp, path)

  def load_checkpoint(self, path: str | os.PathLike) -> RunState:
    """Restores a checkpoint written by this configuration; anything else raises ValueError."""
    try:
      with open(path, "rb") as f:
        payload = serialization.msgpack_restore(f.read())
    except FileNotFoundError:
      raise ValueError(f"no checkpoint at {path}") from None
    except Exception as err:
      raise ValueError(f"{path} is not a readable checkpoint ({err})") from None
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
      raise ValueError(f"{path} is not a dats-jax checkpoint")
    saved = TrainConfig.from_dict(json.loads(payload["config"]))
    mine = self.config
    if dataclasses.replace(saved, trials=mine.trials) != mine:
      raise ValueError(f"{path} was written by a different configuration")
    if saved.trials > mine.trials:
      raise ValueError("cannot resume with fewer trials than the checkpoint was made for")
    template = self.init()
    try:
      model = serialization.from_state_dict(template.model, payload["model"])
      buf = payload["buffer"]
      buffer = ReplayBuffer(**{k: jnp.asarray(buf[k]) for k in ReplayBuffer._fields})
    except (KeyError, ValueError, TypeError) as err:
      raise ValueError(f"{path} is damaged ({err})") from None
    # The checkpoint holds the filled rows only (and a longer run has a larger capacity):
    # copy them into this run's capacity.
    rows, cap = buffer.obs.shape[1], template.buffer.capacity
    if rows > cap:
      raise ValueError(f"{path} is damaged (more buffer rows than the run's capacity)")
    size, cursor = np.asarray(buffer.size), np.asarray(buffer.cursor)
    # The capacity, (trials + 1) x T, is never exceeded within a run, so rows [0, size) are
    # in the order written and the cursor is at size, or at 0 once the last trial filled the
    # buffer exactly. Continuing at 0 in a larger buffer (--resume --trials more) would
    # overwrite the oldest trials and leave never-written zero rows inside [0, size).
    if not np.all((cursor == size) | ((cursor == 0) & (size == rows))):
      raise ValueError(f"{path} is damaged (buffer cursor {cursor.tolist()} does not follow "
                       f"its sizes {size.tolist()})")
    if rows != cap:
      pad = lambda new, old: new.at[:, :rows].set(old)
      buffer = template.buffer._replace(obs=pad(template.buffer.obs, buffer.obs),
                                        action=pad(template.buffer.action, buffer.action),
                                        next_obs=pad(template.buffer.next_obs, buffer.next_obs),
                                        size=buffer.size, cursor=buffer.size % cap)
    for a, b in zip(jax.tree_util.tree_leaves(template.model), jax.tree_util.tree_leaves(model)):
      if np.shape(a) != np.shape(b):
        raise ValueError(f"{path} is damaged (a model array has shape {np.shape(b)})")
    model = jax.tree_util.tree_map(jnp.asarray, model)
    seed_keys = jax.random.wrap_key_data(jnp.asarray(payload["seed_keys"]))
    return self.place(RunState(seed_keys, model, buffer, int(payload["trial"]),
                               tuple(json.loads(payload["history"]))))

  def save_models(self, path: str | os.PathLike, state: RunState, seed: int = 0) -> None:
    """Writes seed ``seed``'s ensemble as a model file (for planning at another delay)."""
    one = jax.tree_util.tree_map(lambda x: gather(x)[seed], state.model)
    save_model(path, self.model, one)


def make_experiment(config: TrainConfig, devices: int | str | None = None) -> Experiment:
  """The experiment for ``config.algo``: model-based or model-free."""
  if config.algo in MODEL_FREE_ALGOS:
    from dats_jax.modelfree import ModelFreeExperiment  # it builds on Experiment
    return ModelFreeExperiment(config, devices)
  return Experiment(config, devices)


def wants_compile_ahead(compile_ahead: bool | None) -> bool:
  """``compile_ahead`` as given, or for ``None`` whether an accelerator computes
  (:func:`dats_jax.writer.overlap_by_default`: off the CPU, where the host is otherwise idle)."""
  return overlap_by_default() if compile_ahead is None else compile_ahead


def run(experiment: Experiment, state: RunState | None = None,
        progress_fn: Callable[[int, dict], None] | None = None,
        checkpoint_path: str | os.PathLike | None = None,
        compile_ahead: bool | None = None) -> RunState:
  """Runs every remaining trial, reporting each through ``progress_fn(trial, metrics)`` and
  checkpointing after each one when ``checkpoint_path`` is given.

  With ``compile_ahead`` the first learning trial's programs compile on background threads
  from the start (:meth:`Experiment.compile_ahead`), beside trial 0 and each other; ``None``
  (the default): only on an accelerator, where the host is otherwise idle
  (:func:`dats_jax.writer.overlap_by_default`).

  On an accelerator each checkpoint is written on a background thread while the next trial
  runs (:mod:`dats_jax.writer`); the function returns (or raises, Ctrl-C included) only once
  the last one is complete on disk.
  """
  state = experiment.init() if state is None else state
  if wants_compile_ahead(compile_ahead):
    experiment.compile_ahead(state)
  with BackgroundWriter() as writer:
    while state.trial <= experiment.config.trials:
      state, metrics = experiment.run_trial(state)
      if checkpoint_path is not None:
        writer.submit(experiment.save_checkpoint, checkpoint_path, state)
      if progress_fn is not None:
        progress_fn(state.trial - 1, metrics)
  return state


# TrainConfig and the sweep helpers live in dats_jax.config; they are re-exported here.
__all__ = ["CHECKPOINT_FORMAT", "OBS_DELAY_ALGOS", "SWEEP_ALGOS", "TrainConfig", "metrics_at_delay",
           "trial_metrics", "RunState", "Trajectory", "Experiment", "make_experiment", "run"]
