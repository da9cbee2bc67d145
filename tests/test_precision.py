"""Reduced-precision planning: fp8 operands emulated on the XLA layers, and the plan-quality
check (benchmarking.precision_check) on a model trained on a task."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig
from dats_jax.models.ensemble import round_operand
from dats_jax.planning import PlannerConfig, make_model_planner, make_model_propagator


def test_fp8_operands_saturate_where_a_cast_would_overflow():
  """round_operand: fp8 clips to the type's largest finite value (448 for e4m3fn, 57344 for
  e5m2) before the cast, where jnp's cast gives NaN (e4m3fn) or inf (e5m2); inside the range
  it is the plain cast; other types are plainly cast."""
  x = jnp.array([1e6, -1e6, 300.0, 1.0, -0.3, 3e-3, 0.0])
  for dt, big in ((jnp.float8_e4m3fn, 448.0), (jnp.float8_e5m2, 57344.0)):
    got = np.asarray(round_operand(x, dt).astype(jnp.float32))
    assert got.dtype == np.float32 and np.all(np.isfinite(got))
    assert (got[0], got[1]) == (big, -big)
    np.testing.assert_array_equal(got[2:], np.asarray(x[2:].astype(dt).astype(jnp.float32)))
    assert not np.all(np.isfinite(np.asarray(x[:2].astype(dt).astype(jnp.float32))))
  np.testing.assert_array_equal(round_operand(x, jnp.bfloat16), x.astype(jnp.bfloat16))


def _tiny_model():
  model = DynamicsModel(EnsembleConfig(5, (16, 16), weight_decays=(0.0,) * 3), 3, 1)
  return model, model.init(jax.random.key(0))


def test_fp8_compute_dtypes_plan_on_the_xla_kernel_only():
  """float8_e4m3fn and float8_e5m2 are refused by the kernels that lack them, all but "xla"
  (and "wgmma-rollout" for float8_e4m3fn: tests/test_fp8_rollout.py), by the config and the
  propagator alike; on "xla" the model's outputs move by about fp8's rounding (more than
  bf16's, less than the outputs themselves) and a plan comes out finite."""
  model, state = _tiny_model()
  for dt in ("float8_e4m3fn", "float8_e5m2"):
    for kernel in ("fused", "wgmma", *(("wgmma-rollout",) if dt == "float8_e5m2" else ())):
      with pytest.raises(ValueError, match="runs on kernel 'xla'"):
        PlannerConfig(horizon=2, population=4, elites=2, compute_dtype=dt, kernel=kernel,
                      propagation="tsinf")
      with pytest.raises(ValueError, match="runs on kernel 'xla'"):
        make_model_propagator(model, "tsinf", dt, kernel)
  x = jax.random.normal(jax.random.key(1), (5, 64, 4))
  with jax.default_matmul_precision("highest"):
    ref, _ = model.apply(state.params, state.normalizer, x)
    err = {dt: float(jnp.max(jnp.abs(model.apply(state.params, state.normalizer, x, dt)[0]
                                      - ref)))
           for dt in ("bfloat16", "float8_e4m3fn", "float8_e5m2")}
  scale = float(jnp.max(jnp.abs(ref)))
  assert err["bfloat16"] < err["float8_e4m3fn"] < err["float8_e5m2"] < 0.5 * scale, err
  assert err["float8_e4m3fn"] > 1e-3 * scale, err
  cfg = PlannerConfig(horizon=3, population=8, elites=2, iterations=2, particles=5,
                      propagation="tsinf", compute_dtype="float8_e4m3fn")
  planner = make_model_planner(cfg, model, benchmarking._bench_reward,
                               benchmarking._bench_termination, 1)
  action, _, _ = jax.jit(planner.act)(jax.random.key(2), state, planner.init(),
                                      jnp.zeros(3), jnp.zeros((1, 1)), jnp.int32(1))
  assert action.shape == (1,) and bool(jnp.all(jnp.isfinite(action)))


@pytest.fixture(scope="module")
def pendulum_model():
  return benchmarking.trained_model("pendulum", transitions=2000, envs=20, epochs=30,
                                    hidden=(32, 32))


def test_trained_model_learns_the_pendulum(pendulum_model):
  """Learning check: 30 epochs on 2,000 random-action pendulum transitions leave the ensemble's
  held-out squared error under 5% of the targets' variance (a fresh model: about 100%); its
  observations are the steps' start states (on the unit circle in cos, sin)."""
  tr = pendulum_model
  assert tr.obs.shape == (2000, 3)
  np.testing.assert_allclose(jnp.hypot(tr.obs[:, 0], tr.obs[:, 1]), 1.0, atol=1e-5)
  assert tr.heldout_rel_mse < 0.05, tr.heldout_rel_mse
  fresh = benchmarking.trained_model("pendulum", transitions=200, envs=20, epochs=1,
                                     hidden=(32, 32), seed=1)
  assert fresh.heldout_rel_mse > tr.heldout_rel_mse


def test_precision_check_plans_with_the_trained_model_and_its_tasks_reward(pendulum_model):
  """With ``trained``, precision_check plans with that model and scores with the task's own
  reward: a task whose reward is 1 a step gives every plan the return delay + horizon. It
  reports the model's held-out fit and the targets' size and error at its start states."""
  class Ones:
    def reward_fn(self, obs, action, next_obs):
      return jnp.ones(next_obs.shape[:-1])

    def termination_fn(self, next_obs):
      return jnp.zeros(next_obs.shape[:-1])

  tr = pendulum_model._replace(task=Ones())
  size = dict(problem="pendulum", propagation="tsinf", particles=5, cases=2, population=8,
              elites=2, iterations=1, delay=2)
  got = benchmarking.precision_check(compute_dtype="float8_e4m3fn", trained=tr, blind=True,
                                     **size)
  horizon = benchmarking.PLANNER_PROBLEMS["pendulum"]["horizon"]
  for case in got["cases"]:
    for r in ("return_ref", "return_low", "return_ref2", "return_blind"):
      assert case[r] == pytest.approx(2 + horizon)
  assert got["model"] == "trained on Ones"
  assert got["model_heldout_rel_mse"] == tr.heldout_rel_mse
  assert got["target_mean_abs"] > 0.0 and 0.0 < got["target_max_abs_error"]
  fresh = benchmarking.precision_check(compute_dtype="bfloat16", **size)
  assert fresh["model"] == "fresh" and "model_heldout_rel_mse" not in fresh
  assert "mean_return_abs_gap_blind" not in fresh and got["mean_return_abs_gap_blind"] == 0.0
  with pytest.raises(ValueError, match="not problem 'walker2d'"):
    benchmarking.precision_check(compute_dtype="bfloat16", trained=tr,
                                 **{**size, "problem": "walker2d"})


def test_precision_check_sees_a_blind_models_plans_lose(pendulum_model):
  """The check's control: on the trained pendulum with its own reward, plans by a fresh model
  (blind) lose more than 3 times as much return against the float32 plan as a second float32
  plan from another key does, so a gap like float32's own means the plans are as good."""
  got = benchmarking.precision_check(
      problem="pendulum", propagation="tsinf", particles=5, cases=3, population=100,
      elites=10, iterations=3, delay=2, compute_dtype="bfloat16", trained=pendulum_model,
      blind=True)
  assert (got["mean_return_abs_gap_blind"]
          > 3 * got["mean_return_abs_gap_float32_vs_float32"]), got
