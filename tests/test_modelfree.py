"""Model-free baselines: SAC, augmented-state SAC and RTAC on the same tasks and delay layer."""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax.cli import main
from dats_jax.modelfree import SACAgent, SACConfig
from dats_jax.modelfree import ModelFreeExperiment
from dats_jax.trainer import TrainConfig, run

AGENT = ["--agent-hidden", "16,16", "--agent-batch-size", "8", "--episode-length", "20"]


@pytest.mark.parametrize("algo, delay", [("sac", 0), ("sac-aug", 2), ("rtac", 1)])
def test_cli_runs_each_baseline(tmp_path, capsys, algo, delay):
  out = tmp_path / algo
  code = main(["train", "--algo", algo, "--delay", str(delay), "--trials", "1", "--seeds", "2",
               "--out", str(out)] + AGENT)
  assert code == 0, capsys.readouterr().err
  rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
  assert [r["trial"] for r in rows] == [0, 1]
  assert rows[1]["train/env_steps"] == 40 and "agent/alpha" in rows[1]
  assert (out / "learning_curve.png").exists() and (out / "model.msgpack").exists()


def test_rtac_replaces_only_the_newest_pending_action():
  agent = SACAgent("rtac", SACConfig(hidden_sizes=(8,)), obs_size=3 + 2 * 2, action_size=2,
                   delay=2)
  x = jnp.arange(7.0)[None]
  np.testing.assert_array_equal(agent._with_action(x, jnp.array([[-1.0, -2.0]])),
                                [[0, 1, 2, 3, 4, -1, -2]])


def test_sac_update_changes_every_network_and_stays_finite():
  agent = SACAgent("sac", SACConfig(hidden_sizes=(8,), batch_size=4), 3, 1)
  st = agent.init(jax.random.key(0))
  obs = jax.random.normal(jax.random.key(1), (4, 3))
  batch = (obs, jnp.zeros((4, 1)), jnp.concatenate([obs, jnp.ones((4, 1)), jnp.zeros((4, 1))],
                                                   -1))
  new, m = jax.jit(agent.update)(jax.random.key(2), st, batch)
  for name in ("actor", "critic", "target"):
    before = jax.tree_util.tree_leaves(getattr(st, name))
    after = jax.tree_util.tree_leaves(getattr(new, name))
    assert any(not np.allclose(a, b) for a, b in zip(before, after)), name
  assert all(np.isfinite(float(v)) for v in m.values())


def test_model_free_resume_matches_uninterrupted(tmp_path):
  cfg = TrainConfig(algo="rtac", env="pendulum", delay=1, trials=2, seeds=2, episode_length=20,
                    sac=SACConfig(hidden_sizes=(16,), batch_size=8))
  straight = run(ModelFreeExperiment(cfg))
  exp = ModelFreeExperiment(cfg)
  state, _ = exp.run_trial(exp.init())
  exp.save_checkpoint(tmp_path / "ckpt", state)
  exp2 = ModelFreeExperiment(cfg)
  resumed = run(exp2, exp2.load_checkpoint(tmp_path / "ckpt"))
  assert [h["eval/returns"] for h in straight.history] == \
      [h["eval/returns"] for h in resumed.history]


def test_model_free_agents_learn_on_the_lagged_augmented_state():
  # Observations k = 2 steps late, n = 1: x_t = (s_{t-2}, a_{t-2}, a_{t-1}, the pending one),
  # S + (k + n) A wide, and each recorded x_{t+1} is x_t's actions shifted by one with the
  # chosen action last (the known part RTAC's critic relies on).
  cfg = TrainConfig(algo="rtac", env="pendulum", delay=1, obs_delay=2, trials=1, seeds=1,
                    episode_length=12, sac=SACConfig(hidden_sizes=(16,), batch_size=8))
  exp = ModelFreeExperiment(cfg)
  assert exp.env.observation_size == 3 + 3 * 1
  state = run(exp)
  size = int(state.buffer.size[0])
  x, a, packed = (np.asarray(v[0, :size]) for v in (state.buffer.obs, state.buffer.action,
                                                     state.buffer.next_obs))
  x_next = packed[:, :-2]
  np.testing.assert_allclose(x_next[:, 3:5], x[:, 4:6], atol=1e-6)
  np.testing.assert_allclose(x_next[:, 5], a[:, 0], atol=1e-6)
  T = cfg.episode_length
  np.testing.assert_allclose(x[1:T], x_next[:T - 1], atol=1e-6)   # trial 0's episode, in order
  np.testing.assert_allclose(x[:3, :3], np.repeat(x[:1, :3], 3, 0))  # s_0 seen until t = k
  assert not np.allclose(x[3, :3], x[0, :3])
  with pytest.raises(ValueError, match="not by sac"):
    TrainConfig(algo="sac", delay=0, obs_delay=1)


@pytest.mark.parametrize("kwargs, match", [
    (dict(algo="sac", delay=2), "undelayed"),
    (dict(algo="rtac", delay=0), "at least 1"),
    (dict(algo="sac-aug", delay=2, max_delay=4), "fixed delay"),
])
def test_model_free_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    TrainConfig(**kwargs)


@pytest.mark.slow
def test_sac_learns_pendulum_without_delay(tmp_path):
  """SAC (quick preset, 2 x 128) on pendulum: the mean of the last three trials beats the
  random first trial by at least 500 within 25 episodes (random: about -1000 to -1200; SAC
  reached about -120 by episode 20 on this machine)."""
  out = tmp_path / "sac"
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  cmd = [sys.executable, "-m", "dats_jax.cli", "train", "--algo", "sac", "--env", "pendulum",
         "--trials", "24", "--seeds", "2", "--out", str(out)]
  proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stderr
  rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
  late = np.mean([r["eval/return_mean"] for r in rows[-3:]])
  assert late > rows[0]["eval/return_mean"] + 500, [r["eval/return_mean"] for r in rows]
