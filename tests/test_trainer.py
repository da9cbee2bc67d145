"""The outer training loop: variants, resume equivalence, transfer."""

import dataclasses

import jax
import numpy as np
import pytest

from dats_jax.models import EnsembleConfig
from dats_jax.planning import PlannerConfig
from dats_jax.trainer import Experiment, TrainConfig, run, transfer_matrix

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
  del exp, state
  exp2 = Experiment(cfg)
  resumed = run(exp2, exp2.load_checkpoint(tmp_path / "ckpt"))
  for a, b in zip(straight.history, resumed.history):
    assert a["eval/returns"] == b["eval/returns"]
  for a, b in zip(jax.tree_util.tree_leaves(straight.model),
                  jax.tree_util.tree_leaves(resumed.model)):
    np.testing.assert_array_equal(a, b)
  np.testing.assert_array_equal(straight.buffer.obs, resumed.buffer.obs)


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
  assert result["transitions_per_model"] == 40


def test_planning_at_another_delay_compiles_nothing(compile_count):
  exp = Experiment(TrainConfig(algo="dats", env="pendulum", delay=1, max_delay=4, trials=1,
                               **TINY))
  state = run(exp)
  exp.evaluate(state, 1)
  before = compile_count()
  for n in (0, 2, 4):
    assert exp.evaluate(state, n).shape == (2,)
  assert compile_count() == before


@pytest.mark.parametrize("kwargs, match", [
    (dict(algo="nope"), "unknown algorithm"),
    (dict(algo="pets", delay=2), "undelayed"),
    (dict(delay=-1), "non-negative"),
    (dict(delay=3, max_delay=2), "max_delay"),
])
def test_train_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    TrainConfig(**kwargs)
