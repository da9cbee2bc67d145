"""CEM and the delay-aware trajectory-sampling planner."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax import envs
from dats_jax.models import DynamicsModel, EnsembleConfig
from dats_jax.planning import (CEMConfig, PlannerConfig, cem_optimize, make_model_planner,
                               make_model_propagator,
                               make_planner, rollout_candidates, rollout_prefix, select_elites,
                               make_true_model_episodes, true_propagator)


def test_cem_converges_on_a_quadratic():
  target = jnp.array([[0.3, -0.5], [0.8, 0.1], [-0.2, 0.0]])
  objective = lambda key, x: -jnp.sum(jnp.square(x - target), axis=(1, 2))
  res = cem_optimize(jax.random.key(0), objective, jnp.zeros((3, 2)), jnp.full((3, 2), 0.25),
                     -jnp.ones(2), jnp.ones(2), CEMConfig(400, 40, 12, 0.1))
  np.testing.assert_allclose(res.elite_mean, target, atol=0.02)


def test_planted_non_finite_return_never_among_elites():
  returns = jnp.array([1.0, jnp.nan, 3.0, jnp.inf, -2.0, 5.0, -jnp.inf])
  idx = set(np.asarray(select_elites(returns, 3)).tolist())
  assert idx == {0, 2, 5}
  # In a full CEM run: the best region returns NaN; CEM must not go there.
  def objective(key, x):
    value = -jnp.sum(jnp.square(x - 0.9), axis=(1, 2))
    return jnp.where(x[:, 0, 0] > 0.5, jnp.nan, value)
  res = cem_optimize(jax.random.key(1), objective, jnp.zeros((1, 1)), jnp.full((1, 1), 0.25),
                     -jnp.ones(1), jnp.ones(1), CEMConfig(200, 20, 8, 0.1))
  assert float(res.elite_mean[0, 0]) <= 0.5
  assert np.isfinite(float(res.elite_return))


def _pendulum_episode_fn(aware: bool, max_delay: int = 4, horizon: int = 30, pop: int = 200):
  cfg = PlannerConfig(horizon=horizon, population=pop, elites=pop // 10, iterations=5,
                      particles=1, propagation="expectation", delay_aware=aware)
  return make_true_model_episodes(envs.make("pendulum"), cfg, max_delay)


def test_true_model_planner_swings_up_and_dats_handles_delay():
  keys = jax.random.split(jax.random.key(0), 4)
  aware, blind = _pendulum_episode_fn(True), _pendulum_episode_fn(False)
  r_random = float(aware(keys, 0, True).mean())
  r0 = float(aware(keys, 0, False).mean())
  r_dats = float(aware(keys, 4, False).mean())
  r_blind = float(blind(keys, 4, False).mean())
  # gymnasium calls about -150 a good pendulum controller; random actions score about -1200.
  assert r0 > -300, (r0, r_random)
  assert r_random < -900
  # Scores normalised between random actions (0) and no-delay planning (1):
  score = lambda r: (r - r_random) / (r0 - r_random)
  assert score(r_dats) >= 0.9, (r0, r_dats, r_blind, r_random)
  assert score(r_blind) < score(r_dats) - 0.2, (r0, r_dats, r_blind, r_random)


def test_true_model_episodes_in_chunks_match_one_call():
  """chunk=C runs the same steps with the same keys C at a time: rewards, states and sums
  equal the one-call episode's (planned and random), and progress_fn sees each chunk end."""
  cfg = PlannerConfig(horizon=4, population=10, elites=2, iterations=2, particles=1,
                      propagation="expectation", horizon_includes_delay=True)
  task, keys = envs.make("pendulum"), jax.random.split(jax.random.key(3), 2)
  whole = make_true_model_episodes(task, cfg, max_delay=2, steps=12, per_step=True)
  parts = make_true_model_episodes(task, cfg, max_delay=2, steps=12, per_step=True, chunk=4)
  seen = []
  one, chunked = whole(keys, 2), parts(keys, 2, progress_fn=seen.append)
  r = one.reward
  assert seen == [4, 8, 12] and chunked.reward.shape == (2, 12)
  for a, b in zip(chunked, one):
    assert a.shape == b.shape
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)
  summed = make_true_model_episodes(task, cfg, max_delay=2, steps=12, chunk=6)
  np.testing.assert_allclose(summed(keys, 2), r.sum(axis=1), rtol=1e-5)
  np.testing.assert_allclose(parts(keys, 2, True).reward, whole(keys, 2, True).reward, rtol=1e-6)
  with pytest.raises(ValueError, match="divisor of the 12 steps"):
    make_true_model_episodes(task, cfg, max_delay=2, steps=12, chunk=5)


def test_true_model_episode_steps_are_the_plants_transitions():
  """per_step=True records (observation, executed action, next observation) triples that the
  task's own dynamics reproduce, chained step to step, with the delay's initial (zero) actions
  executed first: data a dynamics model can be fitted to."""
  cfg = PlannerConfig(horizon=4, population=10, elites=2, iterations=2, particles=1,
                      propagation="expectation", horizon_includes_delay=True)
  task, keys = envs.make("pendulum"), jax.random.split(jax.random.key(5), 2)
  out = make_true_model_episodes(task, cfg, max_delay=2, steps=8, per_step=True)(keys, 2)
  assert out.action.shape == (2, 8, task.action_size)
  assert out.prev_obs.shape == out.obs.shape == (2, 8, task.observation_size)
  np.testing.assert_array_equal(out.prev_obs[:, 1:], out.obs[:, :-1])
  np.testing.assert_array_equal(out.action[:, :2], 0.0)
  assert np.all(np.abs(out.action[:, 2:]) > 0)
  flat = lambda x: x.reshape(-1, x.shape[-1])
  np.testing.assert_allclose(task.true_dynamics(flat(out.prev_obs), flat(out.action)),
                             flat(out.obs), rtol=1e-5, atol=1e-5)
  np.testing.assert_allclose(task.reward_fn(flat(out.prev_obs), flat(out.action),
                                            flat(out.obs)), out.reward.reshape(-1), rtol=1e-5,
                             atol=1e-5)


def test_act_compiles_once_for_every_delay(compile_count):
  task = envs.make("pendulum")
  cfg = PlannerConfig(horizon=5, population=16, elites=4, iterations=2, particles=2)
  planner = make_planner(cfg, true_propagator(task.true_dynamics), task.reward_fn,
                         task.termination_fn, 1)
  act = jax.jit(planner.act)
  obs = jnp.array([1.0, 0.0, 0.0])
  pending = jnp.full((6, 1), 0.5)
  out = act(jax.random.key(0), None, planner.init(), obs, pending, 2)
  jax.block_until_ready(out)
  before = compile_count()
  for n in (0, 3, 6):
    a, state, metrics = act(jax.random.key(n), None, out[1], obs, pending, n)
  jax.block_until_ready(a)
  assert compile_count() == before
  assert a.shape == (1,) and state.mean.shape == (5, 1)


def _loop_reference(dynamics, reward_fn, term_fn, obs, pending, delay, seqs, weights):
  """Plain Python loops over candidates, particles and steps (deterministic dynamics)."""
  out = np.zeros(len(seqs))
  x, pre, alive = np.asarray(obs, np.float64), 0.0, 1.0
  for i in range(delay):
    nxt = np.asarray(dynamics(x, pending[i]))
    pre += float(reward_fn(x, pending[i], nxt)) * alive
    alive *= 1.0 - float(term_fn(nxt))
    x = nxt
  for c, seq in enumerate(seqs):
    xc, total, al = x, pre, alive
    for t, a in enumerate(seq):
      nxt = np.asarray(dynamics(xc, a))
      if weights[t] and al:
        total += float(reward_fn(xc, a, nxt))
      al *= 1.0 - float(term_fn(nxt))
      xc = nxt
    out[c] = total
  return out


@pytest.mark.parametrize("name", ["pendulum", "cartpole"])
def test_scan_rollout_matches_python_loop(name):
  task = envs.make(name)
  prop = true_propagator(task.true_dynamics)
  rng = np.random.default_rng(0)
  obs = jnp.asarray(task.reset(jax.random.key(1)).obs)
  pending = jnp.asarray(rng.uniform(-1, 1, (4, 1)), jnp.float32)
  seqs = jnp.asarray(rng.uniform(-1, 1, (6, 40, 1)), jnp.float32)
  weights = jnp.asarray((np.arange(40) < 37).astype(np.float32))
  for delay in (0, 3):
    x, pre, alive = rollout_prefix(jax.random.key(0), prop, task.reward_fn, task.termination_fn,
                                   None, obs, pending, delay, 2)
    ret = rollout_candidates(jax.random.key(1), prop, task.reward_fn, task.termination_fn, None,
                             x, alive, seqs, weights)
    got = np.asarray(pre[None] + ret)[:, 0]
    ref = _loop_reference(task.true_dynamics, task.reward_fn, task.termination_fn, obs,
                          pending, delay, seqs, weights)
    np.testing.assert_allclose(got, ref, rtol=1e-4, atol=1e-3)


def test_prefix_shares_random_numbers_across_candidates():
  """All candidates start from the same prefix particles: the same pending rollout."""
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(8,), weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  prop = make_model_propagator(model, "ts1")
  task = envs.make("pendulum")
  x, _, _ = rollout_prefix(jax.random.key(0), prop, task.reward_fn, task.termination_fn,
                           state, jnp.zeros(3), jnp.ones((3, 1)), 3, 10)
  assert x.shape == (10, 3)
  # Particles differ from each other (sampling), and the prefix depends only on its key.
  assert float(jnp.std(x[:, 0])) > 0
  x2, _, _ = rollout_prefix(jax.random.key(0), prop, task.reward_fn, task.termination_fn,
                            state, jnp.zeros(3), jnp.ones((3, 1)), 3, 10)
  np.testing.assert_array_equal(x, x2)


def test_prefix_runs_only_the_delays_steps_with_the_masked_scans_numbers():
  """rollout_prefix loops over the first ``delay`` rows of the buffer only: a propagator that
  counts its calls at run time is called ``delay`` times, not D_max; the result (a sampling
  ensemble, so the keys matter) equals the masked full-length scan that interpreted kernels
  keep, for every delay and vmapped over runs of different delays."""
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(8,), weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  ts1 = make_model_propagator(model, "ts1")
  task = envs.make("pendulum")
  pending = jnp.asarray(np.random.default_rng(0).uniform(-1, 1, (6, 1)), jnp.float32)
  obs = jnp.asarray([0.3, -0.2, 0.5])
  calls = []

  def counted(key, params, x, act):
    jax.debug.callback(lambda: calls.append(1))
    return ts1(key, params, x, act)

  def masked(key, params, x, act):
    return ts1(key, params, x, act)
  masked.static_loops_only = True

  def prefix(prop, n, static=0):
    return rollout_prefix(jax.random.key(3), prop, task.reward_fn, task.termination_fn, state,
                          obs, pending, n, 5, static_steps=static)
  run = jax.jit(prefix, static_argnums=(0, 2))
  for static, delays in ((0, (0, 2, 6)), (2, (2, 3, 6)), (6, (6,))):
    for n in delays:
      calls.clear()
      got = jax.block_until_ready(run(counted, n, static))
      assert len(calls) == n, (static, n)
      want = run(masked, n)
      for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-6, atol=1e-6)
  delays = jnp.asarray([0, 1, 4, 6])
  batched = jax.vmap(lambda n: run(counted, n))(delays)
  for i, n in enumerate(delays.tolist()):
    for b, w in zip(batched, run(masked, n)):
      np.testing.assert_allclose(np.asarray(b[i]), np.asarray(w), rtol=1e-6, atol=1e-6)
  np.testing.assert_array_equal(np.asarray(batched[0][0]), np.broadcast_to(obs, (5, 3)))
  # A lower bound that covers the buffer leaves no traced-length loop (one 'while' fewer: on
  # a GPU such a loop reads its predicate back every step; the fixed-length scan stays).
  whiles = lambda static: str(jax.make_jaxpr(lambda n: prefix(ts1, n, static))(3)).count(
      "while[")
  assert whiles(6) == whiles(0) - 1 and whiles(2) == whiles(0)


def test_prefix_rolls_its_fixed_steps_through_a_whole_horizon_rollout():
  """With a ``rollout`` attribute (the whole-horizon kernels) the prefix's first static_steps
  run in one call of it, the rest step by step: on cart-pole's true dynamics, from states
  that terminate inside the prefix, the particles, returns and alive flags equal the step
  loop's, for delays at and past the static steps."""
  task = envs.make("cartpole")
  step = true_propagator(task.true_dynamics)
  used = []

  def with_rollout(key, params, x, act):
    return step(key, params, x, act)

  def whole(key, params, obs, actions):           # [H, N, P, A] -> [H, N, P, S]
    used.append(actions.shape)
    def body(x, act):
      nxt = step(key, params, x, act)
      return nxt, nxt
    return jax.lax.scan(body, obs, actions)[1]
  with_rollout.rollout = whole
  pending = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (6, 1)), jnp.float32)
  for obs in (jnp.asarray([0.0, 0.5, 0.14, 1.0]), jnp.asarray([0.1, 0.0, 0.02, -0.1])):
    for static, delay in ((4, 4), (3, 5), (6, 6)):
      got = rollout_prefix(jax.random.key(0), with_rollout, task.reward_fn, task.termination_fn,
                           None, obs, pending, delay, 3, static_steps=static)
      want = rollout_prefix(jax.random.key(0), step, task.reward_fn, task.termination_fn, None,
                            obs, pending, delay, 3, static_steps=static)
      for g, w in zip(got, want):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), rtol=1e-5, atol=1e-5)
  assert used and all(shape[0] in (3, 4, 6) and shape[1:] == (1, 3, 1) for shape in used)
  used.clear()                                    # whole_steps=False: a step at a time
  rollout_prefix(jax.random.key(0), with_rollout, task.reward_fn, task.termination_fn, None,
                 obs, pending, 4, 3, static_steps=4, whole_steps=False)
  assert not used
  # The first state terminates at the prefix's 4th step (its pole passes 12 degrees): alive
  # is 0 after 4 steps, 1 after 3.
  first = rollout_prefix(jax.random.key(0), with_rollout, task.reward_fn, task.termination_fn,
                         None, jnp.asarray([0.0, 0.5, 0.14, 1.0]), pending, 4, 3, static_steps=4)
  three = rollout_prefix(jax.random.key(0), with_rollout, task.reward_fn, task.termination_fn,
                         None, jnp.asarray([0.0, 0.5, 0.14, 1.0]), pending, 3, 3, static_steps=3)
  assert float(three[2].min()) == 1.0
  assert float(first[2].max()) == 0.0


def _noiseless_model():
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(8,), weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  # Remove aleatoric noise so sampled predictions equal each member's mean.
  params = dict(state.params)
  params["max_logvar"] = jnp.full_like(params["max_logvar"], -40.0)
  params["min_logvar"] = jnp.full_like(params["min_logvar"], -50.0)
  return model, state._replace(params=params)


def _members_used(model, state, prop, key, obs, act):
  """Which member predicted each particle: [N, P] indices (exactly one must match)."""
  n, p, _ = obs.shape
  means = model.predict(jax.random.key(0), state, obs.reshape(n * p, 3), act.reshape(n * p, 1),
                        "mean").reshape(5, n, p, 3)
  out = prop(key, state, obs, act)
  match = np.all(np.isclose(np.asarray(out)[None], np.asarray(means), atol=1e-5), axis=-1)
  assert np.all(match.sum(0) == 1)
  return np.argmax(match, axis=0)


def test_ts1_draws_a_fresh_balanced_member_for_every_particle():
  model, state = _noiseless_model()
  obs = jax.random.normal(jax.random.key(1), (2, 10, 3))
  act = jax.random.uniform(jax.random.key(2), (2, 10, 1))
  prop = jax.jit(make_model_propagator(model, "ts1"))
  draws = np.stack([_members_used(model, state, prop, jax.random.key(i), obs, act)
                    for i in range(300)])                       # [300, N, P]
  # Every block of K = 5 consecutive particles uses each member once.
  blocks = np.sort(draws.reshape(300, 2, 2, 5), axis=-1)
  assert np.all(blocks == np.arange(5))
  # Each particle's member is uniform over keys (binomial(300, 0.2): mean 60, sd 6.9).
  counts = np.stack([np.bincount(draws[:, i, j], minlength=5)
                     for i in range(2) for j in range(10)])
  assert counts.min() > 30 and counts.max() < 90
  # Two particles of one block are not tied to each other: all ordered pairs of members occur.
  pairs = set(zip(draws[:, 0, 0].tolist(), draws[:, 0, 1].tolist()))
  assert len(pairs) == 20


def test_propagation_modes_use_the_right_members():
  model, state = _noiseless_model()
  obs = jax.random.normal(jax.random.key(1), (2, 10, 3))
  act = jax.random.uniform(jax.random.key(2), (2, 10, 1))
  means = model.predict(jax.random.key(0), state, obs.reshape(20, 3), act.reshape(20, 1),
                        "mean").reshape(5, 2, 10, 3)
  tsinf = make_model_propagator(model, "TSinf")(jax.random.key(3), state, obs, act)
  for p in range(10):
    np.testing.assert_allclose(tsinf[:, p], means[p % 5, :, p], rtol=1e-5, atol=1e-6)
  ts1 = make_model_propagator(model, "TS1")(jax.random.key(4), state, obs, act)
  # Each particle matches exactly one member; members are used equally often.
  match = np.all(np.isclose(np.asarray(ts1)[None], np.asarray(means), atol=1e-5), axis=-1)
  assert np.all(match.sum(0) >= 1)
  used = np.argmax(match, axis=0).ravel()
  assert np.bincount(used, minlength=5).tolist() == [4] * 5
  e = make_model_propagator(model, "E")(jax.random.key(5), state, obs, act)
  np.testing.assert_allclose(e, means.mean(0), rtol=1e-5, atol=1e-6)
  ds = make_model_propagator(model, "DS")(jax.random.key(5), state, obs, act)
  np.testing.assert_allclose(ds, means[0], rtol=1e-5, atol=1e-6)
  with pytest.raises(ValueError, match="multiple of the elite members"):
    make_model_propagator(model, "ts1")(jax.random.key(0), state, obs[:, :7], act[:, :7])


@pytest.mark.parametrize("propagation", ["ts1", "expectation"])
def test_fused_kernel_and_unrolled_horizon_plan_the_same(propagation):
  """kernel="fused"/"fused-split" (Pallas, interpreted here) and unroll=H change speed, not the
  plan. Hidden width 48 is two blocks (32 + 16) in fused-split and one of 64 in fused."""
  task = envs.make("pendulum")
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(16, 48), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  base = dict(horizon=4, population=16, elites=4, iterations=2, propagation=propagation,
              particles=5 if propagation == "ts1" else 1)
  plans = {}
  for name, extra in (("xla", {}), ("fused", dict(kernel="fused", block_rows=16)),
                      ("fused-split", dict(kernel="fused-split", block_rows=16)),
                      ("unrolled", dict(unroll=4))):
    planner = make_model_planner(PlannerConfig(**base, **extra), model, task.reward_fn,
                                 task.termination_fn, 1)
    a, ps, m = jax.jit(planner.act)(jax.random.key(1), state, planner.init(), jnp.ones(3),
                                    jnp.full((2, 1), 0.5), 2)
    plans[name] = (np.asarray(a), np.asarray(ps.mean), float(m["plan/predicted_return"]))
  for name in ("fused", "fused-split", "unrolled"):
    np.testing.assert_allclose(plans[name][1], plans["xla"][1], rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(plans[name][2], plans["xla"][2], rtol=1e-4)


def test_wgmma_kernel_plans_like_xla_in_bf16():
  """kernel="wgmma" (Mosaic GPU, interpreted here) predicts what XLA's bf16 path predicts, and
  the vmapped planner (two seeds, one kernel launch per step) plans the same to bf16 rounding.
  float32 is refused: the kernel computes in bf16."""
  task = envs.make("pendulum")
  # Two members: the interpreter's time grows with members x seeds (the member loop itself is
  # checked in test_models); 32 s here for the planner against 87 s with five.
  model = DynamicsModel(EnsembleConfig(2, hidden_sizes=(16, 48), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  obs = jax.random.normal(jax.random.key(5), (2, 10, 3))
  act = jax.random.uniform(jax.random.key(6), (2, 10, 1), minval=-1, maxval=1)
  preds = [make_model_propagator(model, "tsinf", "bfloat16", kernel=k, block_rows=64)(
      jax.random.key(7), state, obs, act) for k in ("xla", "wgmma")]
  np.testing.assert_allclose(preds[1], preds[0], rtol=0.02, atol=0.02)
  base = dict(horizon=3, population=16, elites=4, iterations=2, propagation="expectation",
              particles=1, compute_dtype="bfloat16", block_rows=64)
  plans = {}
  for kernel in ("xla", "wgmma"):
    planner = make_model_planner(PlannerConfig(**base, kernel=kernel), model, task.reward_fn,
                                 task.termination_fn, 1)
    act_fn = jax.jit(jax.vmap(planner.act, in_axes=(0, None, None, 0, None, None)))
    _, ps, m = act_fn(jax.random.split(jax.random.key(1), 2), state, planner.init(),
                      jnp.stack([jnp.ones(3), -jnp.ones(3)]), jnp.full((2, 1), 0.5), 2)
    plans[kernel] = (np.asarray(ps.mean), np.asarray(m["plan/predicted_return"]))
  np.testing.assert_allclose(plans["wgmma"][1], plans["xla"][1], rtol=0.02)
  np.testing.assert_allclose(plans["wgmma"][0], plans["xla"][0], atol=0.05)
  with pytest.raises(ValueError, match="bfloat16"):
    PlannerConfig(kernel="wgmma")


@pytest.mark.parametrize("propagation,sign,limit", [("expectation", -1.0, 0.6),
                                                     ("single", 1.0, 1.2)])
def test_rollout_kernel_scores_and_plans_the_same_with_terminations(propagation, sign, limit):
  """kernel="rollout" (whole horizon in one kernel, scored in one batch) against the step scan,
  on a task where some candidates terminate mid-horizon, with a pending prefix and
  horizon_includes_delay."""
  from dats_jax.planning.planner import rollout_candidates
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(16, 16), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  state = state._replace(params=jax.tree_util.tree_map(lambda p: 3.0 * p, state.params))
  reward = lambda o, a, nxt: 1.0 - 0.1 * jnp.sum(a ** 2, -1) - 0.01 * jnp.sum(nxt ** 2, -1)
  stop = lambda nxt: (sign * nxt[..., 0] > limit).astype(jnp.float32)  # fires mid-horizon
  seqs = jax.random.uniform(jax.random.key(3), (16, 5, 1), minval=-1, maxval=1)
  weights = jnp.array([1.0, 1.0, 1.0, 0.0, 0.0])
  x, alive = jnp.ones((1, 3)), jnp.ones(1)
  scores = {}
  for kernel in ("xla", "rollout"):
    prop = make_model_propagator(model, propagation, kernel=kernel, block_rows=16)
    scores[kernel] = np.asarray(rollout_candidates(jax.random.key(4), prop, reward, stop,
                                                   prop.prepare(state), x, alive, seqs,
                                                   weights))
  np.testing.assert_allclose(scores["rollout"], scores["xla"], rtol=1e-5, atol=1e-5)
  assert len(np.unique(np.round(scores["xla"]))) > 1   # some candidates terminate earlier
  base = dict(horizon=5, population=16, elites=4, iterations=2, propagation=propagation,
              particles=1, horizon_includes_delay=True)
  plans = {}
  for kernel in ("xla", "rollout"):
    planner = make_model_planner(PlannerConfig(**base, kernel=kernel, block_rows=16), model,
                                 reward, stop, 1)
    _, ps, m = jax.jit(planner.act)(jax.random.key(1), state, planner.init(), jnp.ones(3),
                                    jnp.full((2, 1), 0.5), 2)
    plans[kernel] = (np.asarray(ps.mean), float(m["plan/predicted_return"]))
  np.testing.assert_allclose(plans["rollout"][0], plans["xla"][0], rtol=1e-4, atol=1e-4)
  np.testing.assert_allclose(plans["rollout"][1], plans["xla"][1], rtol=1e-4)
  with pytest.raises(ValueError, match="rollout"):
    PlannerConfig(**{**base, "propagation": "ts1", "particles": 5}, kernel="rollout")


def test_tsinf_rollout_kernel_keeps_each_particle_on_its_member():
  """kernel="rollout" with TSinf against the step scan, the members' noise made negligible
  (log-variance pinned near -30) so both are deterministic: the same member per particle
  (p mod K) over the whole horizon gives the same scores; a shifted member map does not."""
  from dats_jax.planning.planner import rollout_candidates
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(16, 16), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  params = dict(state.params)
  params["max_logvar"] = jnp.full_like(params["max_logvar"], -30.0)
  params["min_logvar"] = jnp.full_like(params["min_logvar"], -31.0)
  state = state._replace(params={**params, "layer_0": jax.tree_util.tree_map(
      lambda w: 3.0 * w, params["layer_0"])})
  reward = lambda o, a, nxt: -jnp.sum(nxt ** 2, -1) - 0.1 * jnp.sum(a ** 2, -1)
  stop = lambda nxt: jnp.zeros(nxt.shape[:-1])
  seqs = jax.random.uniform(jax.random.key(3), (8, 6, 1), minval=-1, maxval=1)
  x = jax.random.normal(jax.random.key(5), (10, 3))       # P = 10 = 2 K, distinct particles
  scores = {}
  for kernel in ("xla", "rollout"):
    prop = make_model_propagator(model, "tsinf", kernel=kernel, block_rows=16)
    scores[kernel] = np.asarray(rollout_candidates(jax.random.key(4), prop, reward, stop,
                                                   prop.prepare(state), x, jnp.ones(10), seqs,
                                                   jnp.ones(6)))
  np.testing.assert_allclose(scores["rollout"], scores["xla"], rtol=1e-5, atol=1e-5)
  shifted = np.asarray(rollout_candidates(jax.random.key(4), prop, reward, stop,
                                          prop.prepare(state), jnp.roll(x, 1, axis=0),
                                          jnp.ones(10), seqs, jnp.ones(6)))
  assert np.abs(np.roll(shifted, -1, axis=1) - scores["xla"]).max() > 1e-3
  planner = make_model_planner(PlannerConfig(horizon=6, population=16, elites=4, iterations=2,
                                             propagation="tsinf", particles=5,
                                             kernel="rollout", block_rows=16), model, reward,
                               stop, 1)
  a, _, m = jax.jit(planner.act)(jax.random.key(1), state, planner.init(), jnp.ones(3),
                                 jnp.full((2, 1), 0.5), 2)
  assert np.all(np.isfinite(np.asarray(a))) and np.isfinite(float(m["plan/predicted_return"]))


def test_wgmma_rollout_kernel_scores_and_plans_like_xla_in_bf16():
  """kernel="wgmma-rollout" (TSinf's whole horizon in one Mosaic GPU kernel, interpreted here)
  against XLA's bf16 step scan, the members' noise made negligible so both are deterministic:
  the same scores to bf16 rounding, and the planner (the DATS prefix on XLA) plans the same.
  Other propagations and float32 are refused. Two members, two particles: the interpreter's
  time grows with them (each member's loop is checked in test_models)."""
  from dats_jax.planning.planner import rollout_candidates
  model = DynamicsModel(EnsembleConfig(2, hidden_sizes=(16, 48), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  params = dict(state.params)
  params["max_logvar"] = jnp.full_like(params["max_logvar"], -30.0)
  params["min_logvar"] = jnp.full_like(params["min_logvar"], -31.0)
  state = state._replace(params=params)
  reward = lambda o, a, nxt: -jnp.sum(nxt ** 2, -1) - 0.1 * jnp.sum(a ** 2, -1)
  stop = lambda nxt: jnp.zeros(nxt.shape[:-1])
  seqs = jax.random.uniform(jax.random.key(3), (8, 4, 1), minval=-1, maxval=1)
  x = jax.random.normal(jax.random.key(5), (10, 3))
  scores = {}
  for kernel in ("xla", "wgmma-rollout"):
    prop = make_model_propagator(model, "tsinf", "bfloat16", kernel=kernel, block_rows=64)
    # Op by op for the kernel: inside a jitted computation the interpreter's warp groups can
    # wait on one another for this 2-core machine's two host threads and stall (no GPU has
    # that limit; see test_models.py::test_wgmma_rollout_kernel_matches_...).
    with jax.disable_jit(kernel != "xla"):
      scores[kernel] = np.asarray(rollout_candidates(jax.random.key(4), prop, reward, stop,
                                                     prop.prepare(state), x, jnp.ones(10),
                                                     seqs, jnp.ones(4)))
  np.testing.assert_allclose(scores["wgmma-rollout"], scores["xla"], rtol=0.02, atol=0.02)
  base = dict(horizon=4, population=16, elites=4, iterations=2, propagation="tsinf",
              particles=2, compute_dtype="bfloat16", block_rows=64)
  plans = {}
  for kernel in ("xla", "wgmma-rollout"):
    planner = make_model_planner(PlannerConfig(**base, kernel=kernel), model, reward, stop, 1)
    with jax.disable_jit(kernel != "xla"):
      _, ps, m = planner.act(jax.random.key(1), state, planner.init(), jnp.ones(3),
                             jnp.full((2, 1), 0.5), 2)
    plans[kernel] = (np.asarray(ps.mean), float(m["plan/predicted_return"]))
  np.testing.assert_allclose(plans["wgmma-rollout"][1], plans["xla"][1], rtol=0.02)
  np.testing.assert_allclose(plans["wgmma-rollout"][0], plans["xla"][0], atol=0.05)
  with pytest.raises(ValueError, match="tsinf"):
    PlannerConfig(**{**base, "propagation": "ts1"}, kernel="wgmma-rollout")
  with pytest.raises(ValueError, match="bfloat16"):
    PlannerConfig(**{**base, "compute_dtype": "float32"}, kernel="wgmma-rollout")
  with pytest.raises(ValueError, match="smem or registers"):
    PlannerConfig(**base, kernel="wgmma-rollout", activations="tmem")
  with pytest.raises(ValueError, match="option of kernel 'wgmma-rollout'"):
    PlannerConfig(**base, kernel="wgmma", activations="registers")


def test_planner_passes_its_kernel_options_to_the_wgmma_kernels(monkeypatch):
  """PlannerConfig.activations, swish, mma, half_chunks and stagger (--planner-activations,
  --planner-swish, --planner-mma, --planner-chunks) reach wgmma_rollout.rollout_sampled and
  fused_wgmma.forward; the interpreter runs every setting alike, so the calls themselves are
  what is checked. The wgmma kernels default to swish through tanh and overlapping MMAs, the
  others to exact and serial; a bad value or an option of a kernel that lacks it is refused at
  construction, and a stored config from before the options existed reads as exact and serial
  (what it ran)."""
  from dats_jax.planning import propagation
  seen = []

  def fake_rollout(packed, x0, actions, noise, **kw):
    seen.append(("rollout", kw))
    return jnp.zeros(actions.shape[:-1] + x0.shape[-1:])

  def fake_forward(packed, x, **kw):
    seen.append(("wgmma", kw))
    out = jnp.zeros((2, x.shape[-2], 3))     # (mean, logvar) [K, B, S] for both members
    return out, out

  monkeypatch.setattr(propagation.wgmma_rollout, "rollout_sampled", fake_rollout)
  monkeypatch.setattr(propagation.fused_wgmma, "forward", fake_forward)
  model = DynamicsModel(EnsembleConfig(ensemble_size=2, hidden_sizes=(16,),
                                       weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  base = dict(horizon=3, population=8, elites=2, iterations=1, compute_dtype="bfloat16",
              block_rows=64)
  settings = [("wgmma-rollout", "tsinf", dict(activations="smem")),
              ("wgmma-rollout", "tsinf", dict(activations="registers", swish="exact",
                                             mma="serial")),
              ("wgmma-rollout", "tsinf", dict(half_chunks=True)),
              ("wgmma-rollout", "tsinf", dict(half_chunks=True, stagger=True)),
              ("wgmma-rollout", "tsinf", dict(draws="kernel-early")),
              ("wgmma", "expectation", dict(mma="serial")),
              ("wgmma", "expectation", dict(swish="exact"))]
  for kernel, prop, options in settings:
    cfg = PlannerConfig(**base, kernel=kernel, propagation=prop,
                        particles=2 if prop == "tsinf" else 1, **options)
    planner = make_model_planner(cfg, model, lambda o, a, nxt: -jnp.sum(nxt ** 2, -1),
                                 lambda nxt: jnp.zeros(nxt.shape[:-1]), 1)
    _, ps, _ = planner.act(jax.random.key(1), state, planner.init(), jnp.ones(3),
                           jnp.full((2, 1), 0.5), 2)
    assert ps.mean.shape == (3, 1)
  rollouts = [kw for name, kw in seen if name == "rollout"]
  assert [(kw["activations"], kw["swish"], kw["overlap"], kw["half_chunks"], kw["stagger"])
          for kw in rollouts] == [("smem", "tanh", True, None, None),     # the kernel's choice
                                  ("registers", "exact", False, None, None),
                                  ("smem", "tanh", True, True, None),
                                  ("smem", "tanh", True, True, True),
                                  ("smem", "tanh", True, None, None)]
  # the propagator's prepare lays the ring out in halves once, where the options stream them
  assert [kw["halved"] for kw in rollouts] == [False, False, True, True, False]
  assert [kw["early_draws"] for kw in rollouts] == [False] * 4 + [True]
  steps = {(kw["swish"], kw["overlap"]) for name, kw in seen if name == "wgmma"}
  assert steps == {("tanh", False), ("exact", True)}
  plain = PlannerConfig(**base, kernel="fused", propagation="expectation")
  assert (plain.swish, plain.mma) == ("exact", "serial")
  from dats_jax.trainer import TrainConfig
  old = TrainConfig(env="pendulum", planner=PlannerConfig(
      **base, kernel="wgmma", propagation="expectation")).to_dict()
  assert (old["planner"]["swish"], old["planner"]["mma"]) == ("tanh", "overlap")
  for name in ("swish", "mma"):
    del old["planner"][name]
  read = TrainConfig.from_dict(old).planner
  assert (read.swish, read.mma) == ("exact", "serial")
  with pytest.raises(ValueError, match="exact, tanh or tanh-bf16"):
    PlannerConfig(**base, kernel="wgmma", propagation="expectation", swish="fast")
  with pytest.raises(ValueError, match="serial or overlap"):
    PlannerConfig(**base, kernel="wgmma", propagation="expectation", mma="async")
  with pytest.raises(ValueError, match="option of the wgmma kernels"):
    PlannerConfig(**base, kernel="fused", propagation="expectation", swish="tanh")
  for kernel, activations in (("wgmma", "smem"), ("wgmma-rollout", "registers")):
    with pytest.raises(ValueError, match="half_chunks is an option of kernel 'wgmma-rollout'"):
      PlannerConfig(**base, kernel=kernel, propagation="tsinf", particles=2,
                    activations=activations, half_chunks=True)
  for options in (dict(half_chunks=False, stagger=True),
                  dict(half_chunks=True, stagger=True, mma="serial")):
    with pytest.raises(ValueError, match="stagger needs half_chunks and mma 'overlap'"):
      PlannerConfig(**base, kernel="wgmma-rollout", propagation="tsinf", particles=2, **options)


def test_planner_vmaps_over_seeds():
  task = envs.make("pendulum")
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(8,), weight_decays=(0, 0)), 3, 1)
  cfg = PlannerConfig(horizon=4, population=10, elites=2, iterations=2, particles=5)
  planner = make_planner(cfg, make_model_propagator(model, "tsinf"), task.reward_fn,
                         task.termination_fn, 1)
  states = jax.vmap(model.init)(jax.random.split(jax.random.key(0), 3))
  ps = jax.vmap(lambda _: planner.init())(jnp.arange(3))
  a, ps, m = jax.jit(jax.vmap(planner.act, in_axes=(0, 0, 0, None, None, None)))(
      jax.random.split(jax.random.key(1), 3), states, ps, jnp.zeros(3), jnp.zeros((2, 1)), 1)
  assert a.shape == (3, 1) and np.all(np.abs(a) <= 1.0)
  assert m["plan/predicted_return"].shape == (3,)


@pytest.mark.parametrize("propagation", ["ts1", "expectation"])
def test_min_delay_skips_only_the_steps_no_delay_above_it_scores(propagation):
  """With horizon_includes_delay a candidate's last n steps are never scored; min_delay m
  leaves the last m unrolled. The plan (action, warm start, predicted return) is then the
  same, bitwise, as the full horizon's for every delay >= m; below m it is not (steps that
  count are skipped), which is why the trainer sets m only to delays it runs."""
  task = envs.make("pendulum")
  model = DynamicsModel(EnsembleConfig(hidden_sizes=(16,), weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  base = dict(horizon=6, population=16, elites=4, iterations=2, propagation=propagation,
              particles=5 if propagation == "ts1" else 1, horizon_includes_delay=True)

  def plan(min_delay, delay, **extra):
    planner = make_model_planner(PlannerConfig(**base, min_delay=min_delay, **extra), model,
                                 task.reward_fn, task.termination_fn, 1)
    a, ps, m = jax.jit(planner.act)(jax.random.key(1), state, planner.init(), jnp.ones(3),
                                    jnp.linspace(-1, 1, 4)[:, None], delay)
    return np.asarray(a), np.asarray(ps.mean), float(m["plan/predicted_return"])

  for delay in (2, 3, 4):
    full, cut = plan(0, delay), plan(2, delay)
    for x, y in zip(full, cut):
      np.testing.assert_array_equal(x, y)
  assert plan(2, 1)[2] != plan(0, 1)[2]                  # delay 1 scores step 5: skipped
  # a delay-blind planner plans at delay 0 whatever it is given: nothing is skipped
  for x, y in zip(plan(0, 3, delay_aware=False), plan(2, 3, delay_aware=False)):
    np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize("kwargs, match", [
    (dict(horizon=0), "horizon must be >= 1"),
    (dict(horizon=4, min_delay=4), "min_delay must be in"),
    (dict(min_delay=-1), "min_delay must be in"),
    (dict(kernel="cuda"), "kernel must be"),
    (dict(unroll=0), "unroll must be"),
    (dict(population=10, elites=20), "elites"),
    (dict(propagation="nope"), "propagation must be one of"),
    (dict(alpha=1.0), "alpha"),
])
def test_planner_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    PlannerConfig(**kwargs)
