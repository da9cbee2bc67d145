"""The outer training loop: variants, resume equivalence, transfer."""

import dataclasses
from collections import deque

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax.agents import SACConfig
from dats_jax.models import EnsembleConfig
from dats_jax.planning import PlannerConfig
from dats_jax.planning.planner import Planner
from dats_jax.trainer import Experiment, TrainConfig, make_experiment, metrics_at_delay, run
from dats_jax.transfer import transfer_config, transfer_matrix, transfer_table

TINY = dict(episode_length=20, seeds=2,
            ensemble=EnsembleConfig(hidden_sizes=(16,), weight_decays=(0.0, 0.0), epochs=2),
            planner=PlannerConfig(horizon=5, population=12, elites=3, iterations=2,
                                  particles=5))


@pytest.mark.parametrize("algo, delay, env", [
    ("dats", 2, "pendulum"), ("pets", 0, "pendulum"), ("pets-blind", 2, "cartpole"),
    ("wpets", 2, "pendulum")])
def test_each_variant_runs_and_records_the_right_transitions(algo, delay, env):
  exp = Experiment(TrainConfig(algo=algo, env=env, delay=delay, trials=1, **TINY))
  state = run(exp)
  assert state.trial == 2 and len(state.history) == 2
  for m in state.history:
    assert np.isfinite(m["eval/return_mean"]) and len(m["eval/returns"]) == 2
  size = int(state.buffer.size[0])
  assert 0 < size <= 40
  obs, act, nxt = (np.asarray(x[0, :size]) for x in (state.buffer.obs, state.buffer.action,
                                                     state.buffer.next_obs))
  if algo == "wpets":
    assert obs.shape[1] == 3 + 2  # s plus two pending actions
    # The known shift: the next state's pending slots are this state's shifted by one,
    # followed by the chosen (recorded) action.
    np.testing.assert_allclose(nxt[:, 3], obs[:, 4], atol=1e-6)
    np.testing.assert_allclose(nxt[:, 4], act[:, 0], atol=1e-6)
  elif algo in ("dats", "pets"):
    # Executed actions move the plant: the true dynamics reproduce the next state.
    np.testing.assert_allclose(exp.task.true_dynamics(obs, act), nxt, atol=1e-5)
  else:  # pets-blind pairs s_t with the action chosen at t, which did not move the plant
    assert not np.allclose(exp.task.true_dynamics(obs, act), nxt, atol=1e-3)


def test_resume_gives_the_same_results_as_an_uninterrupted_run(tmp_path):
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=2, **TINY)
  straight = run(Experiment(cfg))
  exp = Experiment(cfg)
  state = exp.init()
  state, _ = exp.run_trial(state)
  state, _ = exp.run_trial(state)
  exp.save_checkpoint(tmp_path / "ckpt", state)
  # Only the filled rows are written: 2 trials of 20 steps out of a capacity of 3 x 20.
  from flax import serialization
  saved = serialization.msgpack_restore((tmp_path / "ckpt").read_bytes())["buffer"]
  assert saved["obs"].shape[:2] == (2, 40) and state.buffer.obs.shape[:2] == (2, 60)
  del exp, state
  exp2 = Experiment(cfg)
  resumed = run(exp2, exp2.load_checkpoint(tmp_path / "ckpt"))
  for a, b in zip(straight.history, resumed.history):
    assert a["eval/returns"] == b["eval/returns"]
  for a, b in zip(jax.tree_util.tree_leaves(straight.model),
                  jax.tree_util.tree_leaves(resumed.model)):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(straight.buffer.obs, resumed.buffer.obs)


def test_first_trials_do_not_depend_on_the_trial_count_and_extending_equals_straight(tmp_path):
  """The buffer's capacity is (trials + 1) x T; the model's bootstrap and minibatch draws must
  not depend on it, so a 1-trial run is the first trials of a 3-trial run, and a 1-trial run
  extended to 3 (`--resume --trials 3`) is the 3-trial run, bit for bit on the CPU: its full
  buffer's cursor (back at 0) must not make trial 2 overwrite trial 0 in the larger buffer, so
  that the model trained for trial 3 sees the same data."""
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=3, **TINY)
  straight = run(Experiment(cfg))
  short_exp = Experiment(dataclasses.replace(cfg, trials=1))
  short = run(short_exp)
  assert [m["eval/returns"] for m in short.history] == [
      m["eval/returns"] for m in straight.history[:2]]
  assert short.history[1]["model/train_nll"] == straight.history[1]["model/train_nll"]
  short_exp.save_checkpoint(tmp_path / "ckpt", short)
  exp = Experiment(cfg)
  extended = run(exp, exp.load_checkpoint(tmp_path / "ckpt"))
  assert [m["eval/returns"] for m in extended.history] == [
      m["eval/returns"] for m in straight.history]
  for a, b in zip(jax.tree_util.tree_leaves(straight.model),
                  jax.tree_util.tree_leaves(extended.model)):
    np.testing.assert_array_equal(a, b)
  for a, b in zip(straight.buffer, extended.buffer):
    np.testing.assert_array_equal(a, b)


def test_a_checkpoint_whose_cursor_does_not_follow_its_sizes_is_refused(tmp_path):
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=1, **TINY)
  exp = Experiment(cfg)
  state, _ = exp.run_trial(exp.init())
  bad = state.buffer._replace(cursor=state.buffer.cursor - 3)
  exp.save_checkpoint(tmp_path / "ckpt", state._replace(buffer=bad))
  with pytest.raises(ValueError, match="cursor .* does not follow its sizes"):
    exp.load_checkpoint(tmp_path / "ckpt")


def test_checkpoint_of_another_config_is_rejected(tmp_path):
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=1, **TINY)
  exp = Experiment(cfg)
  exp.save_checkpoint(tmp_path / "ckpt", exp.init())
  other = Experiment(dataclasses.replace(cfg, seed=5))
  with pytest.raises(ValueError, match="different configuration"):
    other.load_checkpoint(tmp_path / "ckpt")
  (tmp_path / "bad").write_bytes(b"junk")
  with pytest.raises(ValueError, match="not a readable checkpoint|not a dats-jax"):
    exp.load_checkpoint(tmp_path / "bad")


def test_transfer_matrix_plans_at_other_delays_without_retraining():
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=1, **TINY)
  result = transfer_matrix(cfg, [1, 2], [0, 1, 3])
  assert np.array(result["mean"]).shape == (3, 2)
  assert np.all(np.isfinite(result["mean"]))
  returns = np.array(result["returns"])   # [n][i][k]: each seed's episode
  assert returns.shape == (3, 2, cfg.seeds)
  np.testing.assert_allclose(returns.mean(2), result["mean"], rtol=1e-5)
  np.testing.assert_allclose(returns.std(2), result["std"], rtol=1e-5)
  assert result["transitions_per_model"] == 40


def test_a_test_horizon_plans_the_same_models_as_an_experiment_at_that_horizon():
  """Table 1 past the training horizon: with a horizon that counts the pending steps, n = 5
  leaves nothing to plan at H = 5 (refused); --test-horizon 8 plans the trained models exactly
  as an experiment built at H = 8 does, and not as the training horizon does."""
  planner = dataclasses.replace(TINY["planner"], horizon_includes_delay=True)
  cfg = TrainConfig(algo="dats", env="pendulum", delay=1, trials=0, **{**TINY, "planner": planner})
  with pytest.raises(ValueError, match="leaves no optimised action"):
    transfer_config(cfg, [1, 2], [1, 5])
  with pytest.raises(ValueError, match="counts the 5 pending steps"):
    dataclasses.replace(cfg, delay=5)
  exp = Experiment(transfer_config(cfg, [1, 2], [1, 5], test_horizon=8))
  state = run(exp)
  table = transfer_table(exp, state, [1, 5], test_horizon=8)
  assert table["test_horizon"] == 8 and exp.config.planner.horizon == 5
  longer = Experiment(dataclasses.replace(
      exp.config, planner=dataclasses.replace(planner, horizon=8)))
  for r, n in enumerate([1, 5]):
    ref = np.asarray(longer.evaluate(state, n)).reshape(2, cfg.seeds)
    np.testing.assert_allclose(table["returns"][r], ref, rtol=1e-6)
  own = np.asarray(exp.evaluate(state, 1)).reshape(2, cfg.seeds)
  assert not np.allclose(table["returns"][0], own)


def test_a_delay_sweep_is_the_batched_run_at_each_runs_delay():
  """delays=(1, 2) with 2 seeds is the 4-run computation with delays [1, 1, 2, 2] given per run,
  bit for bit, and each run's plant really acts n steps late (trial 0's executed actions start
  with n zero initial actions)."""
  sweep = Experiment(TrainConfig(algo="dats", env="pendulum", delays=(1, 2), trials=1, **TINY))
  assert sweep.config.runs == 4 and sweep.max_delay == 2
  state = run(sweep)
  plain = Experiment(TrainConfig(algo="dats", env="pendulum", delay=1, max_delay=2, trials=1,
                                 **{**TINY, "seeds": 4}))
  ref = plain.init()
  for _ in range(2):
    ref, _ = plain.run_trial(ref, delay=[1, 1, 2, 2])
  for a, b in zip(state.history, ref.history):
    assert a["eval/returns"] == b["eval/returns"] and a["train/delay"] == [1, 1, 2, 2]
  executed = np.asarray(state.buffer.action[:, :3, 0])   # trial 0, first three steps
  for r, n in enumerate([1, 1, 2, 2]):
    assert np.all(executed[r, :n] == 0.0) and np.all(executed[r, n:] != 0.0)
  last = state.history[-1]
  at2 = metrics_at_delay(last, sweep.config, 2)
  assert at2["eval/returns"] == last["eval/returns"][2:] and at2["train/delay"] == 2
  assert at2["eval/return_mean"] == pytest.approx(np.mean(last["eval/returns"][2:]))
  with pytest.raises(ValueError, match="no runs at delay 3"):
    metrics_at_delay(last, sweep.config, 3)


def test_trials_at_the_configs_delays_skip_the_unscored_steps_and_plan_the_same():
  """With a horizon that counts the pending steps, a run at delay n leaves out the last n
  steps of every candidate, which no score counts (PlannerConfig.min_delay): the returns,
  the trained models and the predicted returns equal, bit for bit, those of the same trials
  planned over the whole horizon (run_trial at an explicit delay plans with the planner that
  takes any delay, as evaluate does). Delay-blind and undelayed runs skip nothing."""
  planner = dataclasses.replace(TINY["planner"], horizon_includes_delay=True)
  cfg = TrainConfig(algo="dats", env="pendulum", delay=2, trials=2, **{**TINY, "planner": planner})
  own, whole = Experiment(cfg), Experiment(cfg)
  assert own._run_planner.config.min_delay == 2 and own.planner.config.min_delay == 0
  a, b = own.init(), whole.init()
  for _ in range(3):
    a, _ = own.run_trial(a)
    b, _ = whole.run_trial(b, delay=2)
  for x, y in zip(a.history, b.history):
    for key in ("eval/returns", "plan/predicted_return", "model/train_nll"):
      assert x.get(key, "absent") == y.get(key, "absent"), key
  for x, y in zip(jax.tree_util.tree_leaves(a.model), jax.tree_util.tree_leaves(b.model)):
    np.testing.assert_array_equal(x, y)
  for algo, delay in (("pets-blind", 2), ("pets", 0), ("wpets", 2)):
    other = Experiment(dataclasses.replace(cfg, algo=algo, delay=delay))
    assert other._run_planner is None, algo


def test_planning_at_another_delay_compiles_nothing(compile_count):
  exp = Experiment(TrainConfig(algo="dats", env="pendulum", delay=1, max_delay=4, trials=1,
                               **TINY))
  state = run(exp)
  exp.evaluate(state, 1)
  before = compile_count()
  for n in (0, 2, 4):
    assert exp.evaluate(state, n).shape == (2,)
  assert compile_count() == before


@pytest.mark.parametrize("algo", ["dats", "rtac"])
def test_compile_ahead_compiles_what_the_first_learning_trial_runs(compile_count, algo):
  """Experiment.compile_ahead compiles trial 1's programs (the ensemble's training step and the
  planning rollout; a model-free run's trial) on background threads: they compile there, and
  trial 1 then compiles nothing itself."""
  extra = {} if algo == "dats" else {"sac": SACConfig(hidden_sizes=(16,), batch_size=8)}
  cfg = TrainConfig(algo=algo, env="pendulum", delay=1, trials=1, **TINY, **extra)
  exp = make_experiment(cfg)
  state, _ = exp.run_trial(exp.init())
  before = compile_count()
  futures = exp.compile_ahead(state)
  assert sorted(futures) == (["plan", "train"] if algo == "dats" else ["trial"])
  for future in futures.values():
    future.result()
  ahead = compile_count() - before
  state, metrics = exp.run_trial(state)
  assert ahead >= len(futures) and compile_count() - before == ahead, (ahead, compile_count())
  assert np.isfinite(metrics["eval/return_mean"])
  assert exp.compile_ahead(state) == {}      # no trial left
  random_only = make_experiment(dataclasses.replace(cfg, trials=0))
  assert random_only.compile_ahead(random_only.init()) == {}   # no learning trial


def _policy(xp, obs, pending, delay):
  """A stand-in for the planner: an action that depends on every input it should see."""
  rows = xp.arange(pending.shape[0])[:, None]
  weights = (rows + 1) * (rows < delay)
  return xp.tanh(0.7 * obs[:1] - 0.4 * obs[2:3] + 0.3 * xp.sum(weights * pending, axis=0)
                 + 0.05 * delay)


@pytest.mark.parametrize("algo, n", [("dats", 1), ("pets-blind", 1), ("wpets", 1),
                                     ("wpets", 0)])
def test_observation_delay_feeds_the_planner_what_the_agent_has(algo, n):
  # k = 2 observation delay on top of an n-step action delay, checked against deques: at t the
  # planner gets s_{t-k}, the k executed actions since then and the n pending, and k + n
  # (W-PETS: all of it as one augmented state x_t, planned from with no prefix).
  k, T = 2, 9
  exp = Experiment(TrainConfig(algo=algo, env="pendulum", delay=n, obs_delay=k, trials=1,
                               **dict(TINY, episode_length=T, seeds=1)))
  real = exp.planner
  exp.planner = Planner(real.config, real.init, lambda key, params, ps, obs, pending, delay: (
      _policy(jnp, obs, pending, delay), ps, {"plan/predicted_return": jnp.zeros(())}))
  state = exp.init()
  traj, _ = exp._rollout(jax.random.split(jax.random.key(4), 1), state.model,
                         jnp.array([n], jnp.int32), False)
  obs, act, nxt, rew = (np.asarray(x[0], np.float64)
                        for x in (traj.obs, traj.action, traj.next_obs, traj.reward))
  s0 = obs[0, :3]  # every agent's first sight is the plant's s_0
  s, seen, since = s0, deque([s0] * (k + 1)), deque([np.zeros(1)] * k)
  queue = deque([np.zeros(1)] * n)
  augmented = lambda: np.concatenate([seen[0], *since, *queue])   # x_t = (s_{t-k}, k + n acts)
  for t in range(T):
    x, seen_now = augmented(), seen[0]
    if algo == "wpets":
      chosen = _policy(np, x, np.zeros((0, 1)), 0)
    else:  # (the blind planner drops the pending actions itself; the stand-in sees them)
      chosen = _policy(np, seen_now, np.array(list(since) + list(queue)), k + n)
    queue.append(chosen)
    executed = queue.popleft()
    s_next = np.asarray(exp.task.true_dynamics(jnp.asarray(s, jnp.float32),
                                               jnp.asarray(executed, jnp.float32)))
    seen.append(s_next)
    seen.popleft()
    since.append(executed)
    since.popleft()
    want = {"pets-blind": (seen_now, chosen, seen[0]),   # what it saw at t and t + 1, its choice
            "wpets": (x, chosen, augmented()),           # the augmented transition
            "dats": (s, executed, s_next)}[algo]         # the plant's, lined up after the fact
    for got, ref in zip((obs[t], act[t], nxt[t]), want):
      np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-5, err_msg=f"step {t}")
    if algo == "wpets" and t >= k:   # W-PETS scores the plant's reward of step t - k
      r = exp.plan_reward_fn(jnp.asarray(x), jnp.asarray(chosen), jnp.asarray(augmented()))
      np.testing.assert_allclose(r, rew[t - k], rtol=1e-4, atol=1e-5, err_msg=f"step {t}")
    s = s_next


@pytest.mark.parametrize("kwargs, match", [
    (dict(algo="nope"), "unknown algorithm"),
    (dict(obs_delay=-1), "non-negative"),
    (dict(algo="pets", delay=0, obs_delay=1), "use dats"),
    (dict(algo="sac", delay=0, obs_delay=1), "not by sac, the undelayed reference: use sac-aug"),
    (dict(algo="pets", delay=2), "undelayed"),
    (dict(delay=-1), "non-negative"),
    (dict(delay=3, max_delay=2), "max_delay"),
    (dict(delays=(1, 1)), "distinct"),
    (dict(delays=()), "non-empty"),
    (dict(delays=(1, -2)), "non-negative"),
    (dict(algo="wpets", delays=(1, 2)), "delay sweep is supported by dats and pets-blind"),
    (dict(delay=3, delays=(1, 2)), "one of delays"),
    (dict(delays=(1, 4), max_delay=2), "largest of delays"),
    (dict(planner=PlannerConfig(particles=6, propagation="tsinf")), r"use --particles 5 or"),
    (dict(algo="wpets", ensemble=EnsembleConfig(ensemble_size=4), planner=PlannerConfig(
        particles=6)), r"particles \(6\) must be a multiple of the ensemble's elite members \(4\)"),
    (dict(env_options={"contacts": "brax"}), "takes no option.s. contacts"),
    (dict(env_options=[("n_frames", 2)]), "must be a dict"),
    (dict(env="ant-mbbl", env_options={"contacts": "none"}), "contacts must be one of"),
    (dict(env="ant-mbbl", env_options={"n_frames": 0}), "n_frames must be a positive"),
])
def test_train_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    TrainConfig(**kwargs)


def test_particles_need_splitting_over_the_members_only_for_trajectory_sampling():
  """E and DS average or take one member, so any P passes; with 3 elites of 5, 6 particles do."""
  for prop in ("expectation", "single"):
    TrainConfig(planner=PlannerConfig(particles=2, propagation=prop))
  TrainConfig(ensemble=EnsembleConfig(num_elites=3, holdout_fraction=0.1),
              planner=PlannerConfig(particles=6))
  with pytest.raises(ValueError, match=r"particles \(5\) .* elite members \(3\)"):
    TrainConfig(ensemble=EnsembleConfig(num_elites=3, holdout_fraction=0.1),
                planner=PlannerConfig(particles=5))


@pytest.mark.mjx
def test_task_options_are_recorded_and_build_the_task():
  """A config records every task option (defaults too), round-trips them, and the experiment's
  task is built with them; a config from before they were recorded is refused for MJX tasks
  (their contacts changed then) unless only read, and read for the classic ones."""
  from dats_jax import envs
  default = TrainConfig(env="walker2d-mbbl")
  assert default.env_options == {"n_frames": None, "contacts": "gymnasium", "solver": "converged"}
  brax = TrainConfig(env="walker2d-mbbl", env_options={"contacts": "brax"})
  assert brax.env_options == {"n_frames": None, "contacts": "brax", "solver": "converged"}
  assert TrainConfig.from_dict(brax.to_dict()) == brax != default
  task = Experiment(brax).task
  want = envs.make("walker2d-mbbl", contacts="brax").sys.mj_model.geom_contype
  np.testing.assert_array_equal(task.sys.mj_model.geom_contype, want)
  assert not np.array_equal(Experiment(default).task.sys.mj_model.geom_contype, want)
  legacy = default.to_dict()
  del legacy["env_options"]
  with pytest.raises(ValueError, match="predates recorded task options"):
    TrainConfig.from_dict(legacy)
  # reading old results; every run before the solver option used brax's solver
  assert TrainConfig.from_dict(legacy, strict=False) == TrainConfig(
      env="walker2d-mbbl", env_options={"solver": "brax"})
  before_solver = brax.to_dict()
  del before_solver["env_options"]["solver"]
  assert TrainConfig.from_dict(before_solver).env_options["solver"] == "brax"
  old_pendulum = TrainConfig(env="pendulum").to_dict()
  del old_pendulum["env_options"]
  assert TrainConfig.from_dict(old_pendulum) == TrainConfig(env="pendulum")


def test_a_trial_prepares_the_model_once_and_plans_from_what_prepare_returned():
  """The model is fixed within a trial, so the trainer calls Planner.prepare (the elites'
  weights packed for the planner's kernel) once before the trial's step loop and hands its
  result to every act: a stand-in prepare counts its calls (one a trial, none for a random
  one) and the stand-in act refuses the raw ModelState. The real planner plans the same from prepared
  params as from the ModelState."""
  T = 5
  exp = Experiment(TrainConfig(algo="dats", env="pendulum", delay=1, trials=1,
                               **dict(TINY, episode_length=T, seeds=1)))
  real = exp.planner
  calls = []

  def prepare(state):
    calls.append(1)
    return {"prepared": jax.tree_util.tree_leaves(state)[0]}

  def act(key, params, ps, obs, pending, delay):
    assert isinstance(params, dict) and set(params) == {"prepared"}, type(params)
    return _policy(jnp, obs, pending, delay), ps, {"plan/predicted_return": jnp.zeros(())}

  exp.planner = Planner(real.config, real.init, act, prepare)
  state = exp.init()
  traj, _ = exp._rollout(jax.random.split(jax.random.key(4), 1), state.model,
                         jnp.array([1], jnp.int32), False)
  assert traj.obs.shape[1] == T and len(calls) == 1
  # a random trial prepares nothing
  exp._rollout(jax.random.split(jax.random.key(5), 1), state.model, jnp.array([1], jnp.int32),
               True)
  assert len(calls) == 1
  model = jax.tree_util.tree_map(lambda x: x[0], state.model)
  obs, pending = jnp.ones(3), jnp.full((1, 1), 0.5)
  a_raw, ps_raw, _ = real.act(jax.random.key(1), model, real.init(), obs, pending, 1)
  a_pre, ps_pre, _ = real.act(jax.random.key(1), real.prepare(model), real.init(), obs,
                              pending, 1)
  np.testing.assert_array_equal(a_pre, a_raw)
  np.testing.assert_array_equal(ps_pre.mean, ps_raw.mean)
