"""The probabilistic ensemble and its trainer."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax.models import (DynamicsModel, EnsembleConfig, fit_normalizer, load_model,
                             replay_add, replay_init, save_model)

S, A = 2, 1
SMALL = dict(hidden_sizes=(64, 64), weight_decays=(1e-5, 1e-5, 1e-5), batch_size=64)


def _plant(o, a):
  """A known nonlinear function of (s, a)."""
  return o + 0.1 * np.stack([np.sin(3 * o[:, 0]) * a[:, 0], np.cos(2 * o[:, 1]) - o[:, 0] ** 2],
                            -1)


def _data(n, seed, low=-1.0, high=1.0, noise=0.01):
  rng = np.random.default_rng(seed)
  obs = rng.uniform(low, high, (n, S)).astype(np.float32)
  act = rng.uniform(-1, 1, (n, A)).astype(np.float32)
  nxt = (_plant(obs, act) + noise * rng.normal(size=(n, S))).astype(np.float32)
  return obs, act, nxt


def _buffer(n=2000, seed=0, capacity=2048):
  buf, dropped = replay_add(replay_init(capacity, S, A), *_data(n, seed))
  assert int(dropped) == 0
  return buf


@pytest.fixture(scope="module")
def trained():
  cfg = EnsembleConfig(epochs=40, holdout_fraction=0.1, **SMALL)
  model = DynamicsModel(cfg, S, A)
  state, metrics = model.train(jax.random.key(1), model.init(jax.random.key(0)), _buffer())
  return model, state, metrics


def test_ensemble_fits_a_known_function(trained):
  model, state, metrics = trained
  ev = model.evaluate(state, *_data(1000, seed=9))
  # Noise variance is 1e-4: an MSE within 3x of it and an NLL near log(1e-4) + 1 = -8.2.
  assert float(ev["mse"]) < 3e-4, ev
  assert float(ev["nll"]) < -6.0, ev
  assert float(metrics["model/val_mse"]) < 3e-4


def test_members_disagree_more_off_the_data(trained):
  model, state, _ = trained
  on = _data(500, seed=3)
  off = _data(500, seed=3, low=2.5, high=3.5)
  def spread(obs, act):
    preds = model.predict(jax.random.key(0), state, obs, act, mode="mean")
    return float(jnp.mean(jnp.std(preds, axis=0)))
  def variance(obs, act):
    # The ensemble's predictive variance: mean aleatoric variance + variance of the means.
    x = model.inputs(obs, act)
    mean, logvar = model.apply(state.params, state.normalizer,
                               jnp.broadcast_to(x, (5,) + x.shape))
    return float(jnp.mean(jnp.exp(logvar).mean(0) + mean.var(0)))
  assert spread(*off[:2]) > 5 * spread(*on[:2])
  assert variance(*off[:2]) > 5 * variance(*on[:2])


def test_normaliser_and_targets_round_trip():
  model = DynamicsModel(EnsembleConfig(absolute_target_dims=(1,), **SMALL), S, A)
  obs, act, nxt = _data(100, seed=4)
  back = model.from_targets(obs, model.targets(obs, nxt))
  np.testing.assert_array_equal(back[:, 1], nxt[:, 1])          # absolute: exact
  np.testing.assert_allclose(back[:, 0], nxt[:, 0], rtol=0, atol=2e-7)  # delta: to an ulp
  x = model.inputs(obs, act)
  norm = fit_normalizer(x, jnp.ones(len(x), bool))
  z = (x - norm.mean) / norm.std
  np.testing.assert_allclose(z.mean(0), 0, atol=1e-6)
  np.testing.assert_allclose(z.std(0), 1, atol=1e-5)
  np.testing.assert_allclose(z * norm.std + norm.mean, x, atol=1e-6)
  # A constant column gets std 1 rather than a division by ~0.
  assert float(fit_normalizer(jnp.ones((5, 1)), jnp.ones(5, bool)).std[0]) == 1.0


def test_second_train_call_compiles_nothing_and_shapes(compile_count):
  model = DynamicsModel(EnsembleConfig(epochs=1, **SMALL), S, A)
  state = model.init(jax.random.key(0))
  buf = _buffer(300, capacity=512)
  state, _ = model.train(jax.random.key(1), state, buf)
  buf2, _ = replay_add(buf, *_data(100, seed=7))   # more data, same shapes
  before = compile_count()
  state, metrics = model.train(jax.random.key(2), state, buf2)
  jax.block_until_ready(state)
  assert compile_count() == before
  assert int(metrics["model/num_train"]) == 400
  obs, act = jnp.zeros((7, S)), jnp.zeros((7, A))
  assert model.predict(jax.random.key(0), state, obs, act).shape == (5, 7, S)
  assert model.predict(jax.random.key(0), state, obs, act, "expectation").shape == (7, S)
  assert model.predict(jax.random.key(0), state, obs, act, "single").shape == (7, S)
  grouped = model.predict_grouped(jax.random.key(0), state, jnp.zeros((5, 3, S)),
                                  jnp.zeros((5, 3, A)))
  assert grouped.shape == (5, 3, S)
  with pytest.raises(ValueError, match="mode must be one of"):
    model.predict(jax.random.key(0), state, obs, act, "bogus")


def test_train_vmaps_over_seeds():
  model = DynamicsModel(EnsembleConfig(epochs=2, **SMALL), S, A)
  keys = jax.random.split(jax.random.key(0), 3)
  states = jax.vmap(model.init)(keys)
  bufs = jax.vmap(lambda s: _buffer(200, capacity=256))(jnp.arange(3))
  out, metrics = jax.vmap(model.train)(jax.random.split(jax.random.key(1), 3), states, bufs)
  assert metrics["model/train_nll"].shape == (3,)
  one, _ = model.train(jax.random.split(jax.random.key(1), 3)[1],
                       jax.tree_util.tree_map(lambda x: x[1], states), _buffer(200, capacity=256))
  np.testing.assert_allclose(out.params["output"]["kernel"][1], one.params["output"]["kernel"],
                             rtol=2e-4, atol=2e-6)


def test_non_finite_rows_are_dropped_and_counted():
  obs, act, nxt = _data(10, seed=5)
  nxt[3, 0] = np.nan
  act[7, 0] = np.inf
  buf, dropped = replay_add(replay_init(16, S, A), obs, act, nxt)
  assert int(dropped) == 2 and int(buf.size) == 8
  assert np.all(np.isfinite(buf.next_obs)) and np.all(np.isfinite(buf.action))
  np.testing.assert_array_equal(buf.obs[:8], np.delete(obs, [3, 7], axis=0))
  model = DynamicsModel(EnsembleConfig(epochs=1, **SMALL), S, A)
  state, _ = model.train(jax.random.key(0), model.init(jax.random.key(1)), buf)
  assert all(np.all(np.isfinite(p)) for p in jax.tree_util.tree_leaves(state.params))


def test_replay_buffer_wraps_around():
  buf = replay_init(5, 1, 1)
  for i in range(3):
    x = jnp.arange(3 * i, 3 * i + 3, dtype=jnp.float32)[:, None]
    buf, _ = replay_add(buf, x, x, x)
  assert int(buf.size) == 5 and int(buf.cursor) == 4
  np.testing.assert_array_equal(buf.obs[:, 0], [5, 6, 7, 8, 4])


def test_early_stopping_and_elites():
  cfg = EnsembleConfig(epochs=200, holdout_fraction=0.2, patience=3, num_elites=3, **SMALL)
  model = DynamicsModel(cfg, S, A)
  state, metrics = model.train(jax.random.key(0), model.init(jax.random.key(1)),
                               _buffer(400, capacity=512))
  assert 3 < int(metrics["model/epochs"]) < 200
  val = np.asarray(metrics["model/val_mse_members"])
  np.testing.assert_array_equal(np.sort(np.asarray(state.elites)), np.sort(np.argsort(val)[:3]))
  assert model.predict(jax.random.key(0), state, jnp.zeros((2, S)), jnp.zeros((2, A))).shape \
      == (3, 2, S)


def test_save_then_load_gives_identical_predictions(tmp_path, trained):
  model, state, _ = trained
  path = tmp_path / "model.msgpack"
  save_model(path, model, state)
  model2, state2 = load_model(path)
  assert model2.config == model.config
  obs, act, _ = _data(50, seed=11)
  for mode in ("mean", "expectation"):
    np.testing.assert_array_equal(model.predict(jax.random.key(0), state, obs, act, mode),
                                  model2.predict(jax.random.key(0), state2, obs, act, mode))


def test_load_rejects_corrupt_and_mismatched_files(tmp_path, trained):
  model, state, _ = trained
  bad = tmp_path / "garbage.msgpack"
  bad.write_bytes(b"\x00\x01 not a model")
  with pytest.raises(ValueError, match="not a"):
    load_model(bad)
  good = tmp_path / "model.msgpack"
  save_model(good, model, state)
  truncated = tmp_path / "truncated.msgpack"
  truncated.write_bytes(good.read_bytes()[:1000])
  with pytest.raises(ValueError):
    load_model(truncated)
  # Parameters from a different architecture than the stored config claims.
  other = DynamicsModel(EnsembleConfig(hidden_sizes=(8, 8), weight_decays=(0, 0, 0)), S, A)
  save_model(tmp_path / "other.msgpack", other, other.init(jax.random.key(0)))
  from flax import serialization
  payload = serialization.msgpack_restore((tmp_path / "other.msgpack").read_bytes())
  payload["meta"] = serialization.msgpack_restore(good.read_bytes())["meta"]
  mixed = tmp_path / "mixed.msgpack"
  mixed.write_bytes(serialization.msgpack_serialize(payload))
  with pytest.raises(ValueError, match="shape|match"):
    load_model(mixed)


@pytest.mark.parametrize("kwargs, match", [
    (dict(weight_decays=(1.0,)), "one value per layer"),
    (dict(holdout_fraction=1.5), "holdout_fraction"),
    (dict(patience=3), "needs holdout_fraction"),
    (dict(num_elites=9), "num_elites"),
])
def test_config_validation(kwargs, match):
  with pytest.raises(ValueError, match=match):
    EnsembleConfig(**kwargs)


def test_fused_forward_matches_the_flax_ensemble():
  """The Pallas kernel (interpreted on the CPU) against EnsembleMLP, normaliser folded in."""
  from dats_jax.models import fused
  from dats_jax.models.dynamics import Normalizer
  model = DynamicsModel(EnsembleConfig(5, (20, 24), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  state = state._replace(normalizer=Normalizer(jnp.array([0.5, -1.0, 2.0, 0.3]),
                                               jnp.array([2.0, 0.5, 1.5, 3.0])))
  params = model.elite_params(state)
  k = params["max_logvar"].shape[0]
  x = 3.0 * jax.random.normal(jax.random.key(1), (k, 37, 4))
  ref = model.apply(params, state.normalizer, x)
  got = fused.forward(fused.pack(params, state.normalizer, "float32"), x, block_rows=16)
  for g, r in zip(got, ref):
    assert g.shape == r.shape == (k, 37, 3)
    np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)
  # bf16 operands: within bf16 rounding of the float32 result.
  got = fused.forward(fused.pack(params, state.normalizer, "bfloat16"), x, block_rows=32)
  for g, r in zip(got, ref):
    np.testing.assert_allclose(g, r, rtol=0.05, atol=0.02)
  # Shared rows for every member, and vmapped over seeds (a batched pallas_call).
  got = fused.forward(fused.pack(params, state.normalizer, "float32"), x[0], block_rows=16)
  np.testing.assert_allclose(got[0], model.apply(params, state.normalizer,
                                                 jnp.broadcast_to(x[0], x.shape))[0],
                             rtol=1e-5, atol=1e-5)
  states = jax.vmap(model.init)(jax.random.split(jax.random.key(2), 2))
  packed = jax.vmap(lambda s: fused.pack(model.elite_params(s), s.normalizer, "float32"))(states)
  got = jax.vmap(lambda p, xx: fused.forward(p, xx, block_rows=16))(packed, jnp.stack([x, x]))
  for i in range(2):
    state_i = jax.tree_util.tree_map(lambda a: a[i], states)
    ref_i = model.apply(model.elite_params(state_i), state_i.normalizer, x)
    np.testing.assert_allclose(got[0][i], ref_i[0], rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="block_rows"):
    fused.forward(fused.pack(params, state.normalizer), x, block_rows=24)


def test_fused_split_hidden_blocks_match_the_flax_ensemble():
  """split_hidden: hidden sizes padded to multiples of 16 and cut into power-of-two blocks."""
  from dats_jax.models import fused
  assert fused._chunks(200, True) == (128, 64, 16)
  assert fused._chunks(64, True) == (64,)
  assert fused._chunks(23, True) == (32,)
  assert fused._chunks(200, False) == (256,)
  model = DynamicsModel(EnsembleConfig(3, (40, 80), weight_decays=(0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  params = model.elite_params(state)
  packed = fused.pack(params, state.normalizer, "float32", split_hidden=True)
  # layer 0: 4 inputs -> (32, 16); layer 1: (32, 16) -> (64, 16); output: (64, 16) -> 16.
  shapes = [[[blk.shape[1:] for blk in row] for row in layer] for layer in packed.kernels]
  assert shapes == [[[(16, 32), (16, 16)]],
                    [[(32, 64), (32, 16)], [(16, 64), (16, 16)]],
                    [[(64, 16)], [(16, 16)]]]
  x = 2.0 * jax.random.normal(jax.random.key(1), (3, 21, 4))
  ref = model.apply(params, state.normalizer, x)
  got = fused.forward(packed, x, block_rows=16)
  for g, r in zip(got, ref):
    np.testing.assert_allclose(g, r, rtol=1e-5, atol=1e-5)


def test_wgmma_kernel_matches_the_flax_ensemble():
  """The Mosaic GPU kernel (its interpreter here: shared memory, TMA copies, barriers and wgmma
  simulated) against EnsembleMLP: per-member rows, shared rows, vmapped seeds (folded into
  the member axis), unequal hidden sizes padded to one width, normaliser folded in."""
  from dats_jax.models import fused_wgmma
  from dats_jax.models.dynamics import Normalizer
  model = DynamicsModel(EnsembleConfig(3, (40, 80, 80), weight_decays=(0, 0, 0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  state = state._replace(normalizer=Normalizer(jnp.array([0.5, -1.0, 2.0, 0.3]),
                                               jnp.array([2.0, 0.5, 1.5, 3.0])))
  params = model.elite_params(state)
  packed = fused_wgmma.pack(params, state.normalizer)
  assert packed.ring.shape == (3, 1 + 2 * 2 + 1, 64, 128)  # layer 0: 1 chunk; 2 hidden: 2 each; out
  x = 3.0 * jax.random.normal(jax.random.key(1), (3, 70, 4))   # 70 rows: two blocks, padded
  ref = model.apply(params, state.normalizer, x)
  for rows in (64, 128):        # one or two compute warp groups beside the copying one
    got = fused_wgmma.forward(packed, x, block_rows=rows)
    for g, r in zip(got, ref):   # bf16 operands, float32 accumulation
      assert g.shape == r.shape == (3, 70, 3)
      np.testing.assert_allclose(g, r, rtol=0.02, atol=5e-3)
  # The defaults (above) compute swish through tanh and overlap each chunk's MMAs with the
  # next chunk's wait; here swish exactly, serial MMAs, activations stored 64 columns at a time.
  plain = fused_wgmma.forward(packed, x, block_rows=64, swish="exact", overlap=False,
                              piecewise=True)
  for g, r in zip(plain, ref):
    np.testing.assert_allclose(g, r, rtol=0.02, atol=5e-3)
  with pytest.raises(ValueError, match="computes swish as one of"):
    fused_wgmma.forward(packed, x, swish="relu")
  # The biases ride in the ring by default (ones columns; the bias arrays keep no rows); kept
  # apart, each layer starts with a bias product instead: the same function.
  assert packed.bias.shape == (3, 3, 0) and packed.out_bias.shape == (3, 0, 64)
  apart = fused_wgmma.pack(params, state.normalizer, fold_biases=False)
  assert apart.bias.shape == (3, 3 * 16, 128) and apart.ring.shape == packed.ring.shape
  for g, r in zip(fused_wgmma.forward(apart, x, block_rows=64), model.apply(
      params, state.normalizer, x)):
    np.testing.assert_allclose(g, r, rtol=0.02, atol=5e-3)
  full = DynamicsModel(EnsembleConfig(2, (64,), weight_decays=(0, 0)), 3, 1)   # no spare unit
  s = full.init(jax.random.key(0))
  assert fused_wgmma.pack(full.elite_params(s), s.normalizer).bias.shape == (2, 16, 64)
  with pytest.raises(ValueError, match="spare input columns and hidden units"):
    fused_wgmma.pack(full.elite_params(s), s.normalizer, fold_biases=True)
  shared = fused_wgmma.forward(packed, x[1])
  ref = model.apply(params, state.normalizer, jnp.broadcast_to(x[1], x.shape))
  np.testing.assert_allclose(shared[0], ref[0], rtol=0.02, atol=5e-3)
  states = jax.vmap(model.init)(jax.random.split(jax.random.key(2), 2))
  packs = jax.vmap(lambda s: fused_wgmma.pack(model.elite_params(s), s.normalizer))(states)
  xs = jnp.stack([x[:, :40], 0.5 * x[:, :40]])   # one block a member: two blocks are above
  per_member = jax.vmap(fused_wgmma.forward)(packs, xs)
  per_seed = jax.vmap(fused_wgmma.forward)(packs, xs[:, 0])
  for i in range(2):
    st = jax.tree_util.tree_map(lambda a: a[i], states)
    ref = model.apply(model.elite_params(st), st.normalizer, xs[i])
    np.testing.assert_allclose(per_member[0][i], ref[0], rtol=0.02, atol=5e-3)
    ref = model.apply(model.elite_params(st), st.normalizer,
                      jnp.broadcast_to(xs[i, 0], xs.shape[1:]))
    np.testing.assert_allclose(per_seed[1][i], ref[1], rtol=0.02, atol=5e-3)
  with pytest.raises(ValueError, match="64 or 128"):
    fused_wgmma.forward(packed, x, block_rows=32)
  # 6 outputs stage in 16 columns; fewer ring slots than fit compute the same.
  assert fused_wgmma.output_columns(3) == 16 and fused_wgmma.output_columns(17) == 64
  for g, r in zip(fused_wgmma.forward(packed, x, block_rows=128, slots=2), model.apply(
      params, state.normalizer, x)):
    np.testing.assert_allclose(g, r, rtol=0.02, atol=5e-3)
  with pytest.raises(ValueError, match="ring slots"):
    fused_wgmma.forward(packed, x, slots=5)
  wide = DynamicsModel(EnsembleConfig(2, (300,), weight_decays=(0, 0)), 3, 1)
  with pytest.raises(ValueError, match="at most 256"):
    s = wide.init(jax.random.key(0))
    fused_wgmma.pack(wide.elite_params(s), s.normalizer)


def test_wgmma_kernel_lowers_for_a_gpu():
  """The kernel at the paper's walker2d sizes lowers through Mosaic GPU for CUDA from this CPU
  (layouts, swizzles and copies checked; 184-208 KiB of shared memory with the biases folded
  into the ring, under the 227 KiB limit), with one and two compute warp groups, vmapped over
  seeds as the planner calls it; by default (swish through tanh, overlapping chunk MMAs) and
  with swish exact, serial MMAs and activations stored piecewise; and at the pendulum's sizes,
  whose 6 outputs stage in 16 columns, with the 4 ring slots that leaves room for at 128 rows
  (216 KiB) and with 2."""
  from dats_jax.models import fused_wgmma
  model = DynamicsModel(EnsembleConfig(5, (200, 200, 200, 200)), 17, 6)
  state = model.init(jax.random.key(0))
  packed = fused_wgmma.pack(model.elite_params(state), state.normalizer)
  i, h, layers, _, folded = fused_wgmma._layout(packed)
  assert folded and fused_wgmma.ring_slots(packed, 128) == 3
  assert fused_wgmma._slots(i, h, layers, 2, False) == 2               # with bias products
  pendulum = DynamicsModel(EnsembleConfig(5, (200, 200, 200, 200)), 3, 1)
  p_state = pendulum.init(jax.random.key(0))
  p_packed = fused_wgmma.pack(pendulum.elite_params(p_state), p_state.normalizer)
  assert fused_wgmma.ring_slots(p_packed, 128) == 4
  cases = [(packed, 23, 64, {}), (packed, 23, 128, {}),
           (packed, 23, 128, dict(swish="exact", overlap=False, piecewise=True)),
           (p_packed, 4, 128, {}), (p_packed, 4, 128, dict(slots=2))]
  for pk, width, rows, options in cases:
    call = jax.vmap(lambda p, x: fused_wgmma.forward(p, x, block_rows=rows, interpret=False,
                                                     **options), in_axes=(None, 0))
    exported = jax.export.export(jax.jit(call), platforms=["cuda"])(pk,
                                                                    jnp.zeros((2, 500, width)))
    assert "mosaic_gpu" in exported.mlir_module()


def _sampled_rollout_case(members, hidden, rows, horizon=5):
  """A TSinf roll-out problem whose log-variances bend both bounds (raw about -5 / -2 / 5
  per dimension against bounds -3 and -1), with a normaliser and an absolute target (dim 0):
  (model, params, normaliser, x0 [K, R, 3], actions [K, H, R, 2], noise [K, H, R, 3])."""
  from dats_jax.models.dynamics import Normalizer
  model = DynamicsModel(EnsembleConfig(members, hidden, weight_decays=(0,) * (len(hidden) + 1),
                                       absolute_target_dims=(0,)), 3, 2)
  params = dict(model.elite_params(model.init(jax.random.key(0))))
  out = params["output"]
  params["output"] = {**out, "bias": out["bias"].at[..., 3:].add(jnp.array([-5.0, -2.0, 5.0]))}
  params["max_logvar"] = jnp.full_like(params["max_logvar"], -1.0)
  params["min_logvar"] = jnp.full_like(params["min_logvar"], -3.0)
  norm = Normalizer(jnp.array([0.5, -1.0, 2.0, 0.3, 0.1]), jnp.array([2.0, 0.5, 1.5, 3.0, 1.0]))
  x0 = jax.random.normal(jax.random.key(1), (members, rows, 3))
  acts = jax.random.uniform(jax.random.key(2), (members, horizon, rows, 2), minval=-1, maxval=1)
  eps = jax.random.normal(jax.random.key(3), (members, horizon, rows, 3))
  return model, params, norm, x0, acts, eps


def _sampled_rollout_reference(model, params, norm, x0, acts, eps):
  """TSinf steps of the flax ensemble in a Python loop: states [K, H, R, S] and the bounded
  log-variances [H, K, R, S] met on the way."""
  s, ref, spread = x0, [], []
  for t in range(acts.shape[1]):
    mean, logvar = model.apply(params, norm, model.inputs(s, acts[:, t]))
    spread.append(logvar)
    s = model.from_targets(s, mean + jnp.exp(0.5 * logvar) * eps[:, t])
    ref.append(s)
  return jnp.stack(ref, axis=1), jnp.stack(spread)


def test_the_rollout_kernels_noise_scale_is_the_ensembles_bounded_log_variance():
  """warp_groups.noise_scale (what the whole-horizon kernels multiply their noise by) equals
  exp(logvar / 2) with the ensemble's two softplus bounds, to float32 rounding, for raw
  outputs from far below the lower bound to far above the upper one (exp(-raw) overflowing
  at -100), and it is what pack_rollout's constants feed it."""
  from dats_jax.models import warp_groups, wgmma_rollout as wr
  from dats_jax.models.ensemble import bound_logvar
  raw = jnp.concatenate([jnp.linspace(-100.0, 60.0, 3201), jnp.array([-1e4, 1e4])])[:, None]
  hi, lo = jnp.array([[0.5, -1.0, 2.0]]), jnp.array([[-10.0, -4.0, -3.0]])
  want = jnp.exp(0.5 * bound_logvar(jnp.broadcast_to(raw, (raw.shape[0], 3)), hi, lo))
  got = warp_groups.noise_scale(raw, jnp.exp(-hi), jnp.exp(lo))
  assert bool(jnp.all(jnp.isfinite(got)))
  np.testing.assert_allclose(got, want, rtol=2e-6)
  # far below, var = exp(min); far above, exp(max) + exp(min) (the bounds are soft)
  np.testing.assert_allclose(got[0], jnp.exp(0.5 * lo[0]), rtol=1e-6)
  np.testing.assert_allclose(got[-1], jnp.sqrt(jnp.exp(hi[0]) + jnp.exp(lo[0])), rtol=1e-6)
  model, params, norm, *_ = _sampled_rollout_case(2, (40, 80), 40)
  consts = wr.pack_rollout(params, norm, 3, model.absolute_targets).consts
  np.testing.assert_allclose(consts[:, 0, :3], jnp.exp(-params["max_logvar"][:, 0]), rtol=1e-6)
  np.testing.assert_allclose(consts[:, 1, :3], jnp.exp(params["min_logvar"][:, 0]), rtol=1e-6)


def test_swish_of_the_halved_pre_activation_is_swish_bit_for_bit():
  """The whole-horizon kernel packs its hidden layers at half scale and takes swish of t = h / 2
  (fused_wgmma.swish_function), which for "tanh" drops a multiply an element: for each form
  the interpreter can run, swish computed from t equals the form computed from h as before
  (written out here), bit for bit (h / 2 and 2t are exact), over values from 1e-3 to 1e3 of
  both signs; and the
  packed rings' hidden layers (whole-horizon and per-step kernels) are the unscaled packs'
  halves."""
  from dats_jax.models import fused_wgmma as fw, wgmma_rollout as wr
  mag = jnp.logspace(-3, 3, 4001, dtype=jnp.float32)
  h = jnp.concatenate([mag, -mag, jnp.zeros(1)])
  def bf16_of_h(h):                     # t = h / 2 in bf16, tanh and t tanh t + t rounded
    t = (0.5 * h).astype(jnp.bfloat16).astype(jnp.float32)
    th = jnp.tanh(t).astype(jnp.bfloat16).astype(jnp.float32)
    return (t * th + t).astype(jnp.bfloat16)
  of_h = {"exact": lambda h: h / (1.0 + jnp.exp(-h)),
          "tanh": lambda h: 0.5 * h + 0.5 * h * jnp.tanh(0.5 * h), "tanh-bf16": bf16_of_h}
  for form, full in of_h.items():
    half = fw.swish_function(form, True)(h / 2).astype(jnp.float32)
    np.testing.assert_array_equal(half, full(h).astype(jnp.float32), err_msg=form)
  model, params, norm, *_ = _sampled_rollout_case(2, (40, 80), 40)
  packed = wr.pack_rollout(params, norm, 3, model.absolute_targets)
  scale, wr.HALF = wr.HALF, 1.0
  try:
    unscaled = wr.pack_rollout(params, norm, 3, model.absolute_targets)
  finally:
    wr.HALF = scale
  heads = packed.ring.shape[1] - 2                                  # layer 0, hidden, heads
  np.testing.assert_array_equal(np.asarray(packed.ring[:, :heads], np.float32),
                                0.5 * np.asarray(unscaled.ring[:, :heads], np.float32))
  np.testing.assert_array_equal(packed.ring[:, heads:], unscaled.ring[:, heads:])
  np.testing.assert_array_equal(np.asarray(packed.action_kernel, np.float32),
                                0.5 * np.asarray(unscaled.action_kernel, np.float32))
  # the per-step kernel's pack likewise (folded biases: its last ring chunk is the output's)
  step = fw.pack(params, norm)
  scale, fw.HALF = fw.HALF, 1.0
  try:
    step_unscaled = fw.pack(params, norm)
  finally:
    fw.HALF = scale
  np.testing.assert_array_equal(np.asarray(step.ring[:, :-1], np.float32),
                                0.5 * np.asarray(step_unscaled.ring[:, :-1], np.float32))
  np.testing.assert_array_equal(step.ring[:, -1], step_unscaled.ring[:, -1])


def test_wgmma_rollout_kernel_matches_a_python_loop_of_each_member():
  """wgmma_rollout.rollout_sampled (Mosaic GPU, interpreted) against TSinf steps of the flax
  ensemble in a loop: member k's rows sample its Gaussian with the given (bf16) noise, both
  log-variance bounds bending, a normaliser, an absolute target dimension, ragged rows,
  vmapped seeds (these with 5 ring slots, the most that fit); H = 5 with C = 5 weight chunks per
  step, so with 2, 3 or 4 slots the slot of a chunk changes from step to step. Biases ride on the ones columns: swish of
  the unit pre-activation is 1.0 in bf16."""
  from dats_jax.models import wgmma_rollout as wr
  from dats_jax.models.fused_wgmma import UNIT
  assert jnp.asarray(UNIT / (1.0 + np.exp(-UNIT)), jnp.bfloat16) == 1.0
  model, params, norm, x0, acts, eps = _sampled_rollout_case(2, (40, 80), 70)
  k, h, r = 2, 5, 70
  packed = wr.pack_rollout(params, norm, 3, model.absolute_targets)
  assert packed.ring.shape == (2, 1 + 2 + 2, 64, 128) and packed.ring.shape[1] % 2 == 1

  bf16_eps = eps.astype(jnp.bfloat16).astype(jnp.float32)
  ref, spread = _sampled_rollout_reference(model, params, norm, x0, acts, bf16_eps)
  assert float(spread.max()) > -1.5 and float(spread.min()) < -2.5   # both bounds bend
  # Op by op and with one compute warp group: the interpreter runs each warp group as an XLA
  # computation whose barrier waits block a host thread, and this 2-core machine has two; an
  # enclosing jitted computation (or a third warp group) can leave a waiting group's partner
  # without one, and the run stalls. 128 rows is checked by lowering (below) and on the GPU
  # (benchmarks/gpu_rollout.sh).
  assert wr._slots(128, 1, 5) == 5 and wr._slots(128, 1, 4) == 4 and wr._slots(128, 1, 6) == 3
  assert wr._slots(256, 1, 15) == 3 and wr._slots(256, 2, 15) == 3 and wr._slots(256, 1, 16) == 4
  # Rows roll independently, so the variants after the first take the first 40 rows (one
  # ragged block a member: half the interpreter's time); two blocks are checked by the first.
  x40, acts40, eps40 = x0[:, :40], acts[:, :, :40], eps[:, :, :40]
  with jax.disable_jit():
    got = wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=2)
    seeds = jax.vmap(lambda x: wr.rollout_sampled(packed, x, acts40, eps40, block_rows=64))(
        jnp.stack([x40, -x40]))              # the seeds axis folds into the member axis
    # 3 slots: the slot pattern repeats every 3 steps (one loop pass, then 2 more steps).
    # ... here with swish on packed bf16 pairs (emulated by the interpreter).
    three = wr.rollout_sampled(packed, x40, acts40, eps40, block_rows=64, slots=3,
                               swish="tanh-bf16")
    # Each chunk streamed as two of half the columns (10 ring chunks a step), in 3 slots: the
    # slot pattern again changes from step to step, and each layer sums into two accumulators.
    halves = wr.rollout_sampled(packed, x40, acts40, eps40, block_rows=64, slots=3,
                                half_chunks=True)
    # The defaults compute swish through tanh and overlap each chunk's MMAs with the next
    # chunk's wait (its slot freed one chunk later: with 2 slots, the tightest ring); here
    # swish exactly, serial MMAs, the state read again from shared memory each step and the
    # activations stored 64 columns at a time.
    plain = wr.rollout_sampled(packed, x40, acts40, eps40, block_rows=64, slots=2, swish="exact",
                               overlap=False, state_in="smem", piecewise=True)
  assert got.shape == (k, h, r, 3) and plain.shape == (k, h, 40, 3)
  np.testing.assert_allclose(got, ref, rtol=0.02, atol=0.02)   # bf16 operands, f32 states
  for variant in (plain, three, halves, seeds[0]):
    np.testing.assert_allclose(variant, ref[:, :, :40], rtol=0.02, atol=0.02)
  ref_neg, _ = _sampled_rollout_reference(model, params, norm, -x40, acts40, bf16_eps[:, :, :40])
  np.testing.assert_allclose(seeds[1], ref_neg, rtol=0.02, atol=0.02)
  with pytest.raises(ValueError, match="64 or 128"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=32)
  with pytest.raises(ValueError, match="'smem' or 'registers'"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, activations="tmem")
  with pytest.raises(ValueError, match="computes swish as one of"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, swish="sigmoid")
  with pytest.raises(ValueError, match="'registers' or 'smem'"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, state_in="tmem")
  with pytest.raises(ValueError, match="2 to 5 ring slots"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=6)
  with pytest.raises(ValueError, match="2 to 10 ring slots"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=11, half_chunks=True)
  with pytest.raises(ValueError, match="half chunks with activations='smem'"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, half_chunks=True,
                       activations="registers")
  wide = DynamicsModel(EnsembleConfig(2, (255,), weight_decays=(0, 0)), 3, 1)
  with pytest.raises(ValueError, match="at most 254"):
    s = wide.init(jax.random.key(0))
    wr.pack_rollout(wide.elite_params(s), s.normalizer, 3, wide.absolute_targets)


def test_kernel_noise_is_standard_normal_and_independent_of_the_batch():
  """hashed_noise.kernel_noise (the draws the whole-horizon kernel makes from seed words): moments and
  tails of a standard normal, uncorrelated across neighbouring rows, columns and steps, a
  different stream per seed word pair, and each member's draws the same alone as in a batch
  (they depend on its two words, the step, row and column only)."""
  from scipy import stats
  from dats_jax.models import hashed_noise as hn
  seeds = hn.noise_seeds(jax.random.key(0), 3)
  assert seeds.shape == (3, 2) and seeds.dtype == jnp.uint32
  z = np.asarray(hn.kernel_noise(seeds, 30, 2000, 17))          # 3.06 M draws
  assert z.shape == (3, 30, 2000, 17)
  flat = z.ravel()
  assert abs(flat.mean()) < 3e-3 and abs(flat.std() - 1.0) < 3e-3
  assert abs(stats.skew(flat)) < 0.01 and abs(stats.kurtosis(flat)) < 0.02
  # Tails: P(|z| > 3) = 2.70e-3 (about 8,260 of 3.06 M, sd about 91); 16-bit radii end at 4.9.
  assert abs(np.mean(np.abs(flat) > 3.0) - 2.70e-3) < 3e-4 and np.abs(flat).max() < 5.0
  assert stats.kstest(flat[::7], "norm").pvalue > 1e-3
  for axis in (1, 2, 3):                                     # steps, rows, columns
    a, b = np.moveaxis(z, axis, 0)[:-1].ravel(), np.moveaxis(z, axis, 0)[1:].ravel()
    assert abs(np.corrcoef(a, b)[0, 1]) < 5e-3
  assert abs(np.corrcoef(z[0].ravel(), z[1].ravel())[0, 1]) < 5e-3
  alone = hn.kernel_noise(seeds[1:2], 30, 2000, 17)
  np.testing.assert_array_equal(alone[0], z[1])


def test_paired_kernel_noise_takes_a_cosine_and_a_sine_from_each_hash():
  """kernel_noise(..., paired=32) (the fp8 kernel's paired draws): its first 16 columns are
  the unpaired draws, column 16 + j is the sine of column j's hash (not its cosine, and
  uncorrelated with it, as Box-Muller's pair is independent), and the draws are standard
  normal; an odd or too narrow pairing is refused."""
  from scipy import stats
  from dats_jax.models import hashed_noise as hn
  seeds = hn.noise_seeds(jax.random.key(3), 1)
  z = np.asarray(hn.kernel_noise(seeds, 8, 2000, 32, paired=32))   # 512,000 draws
  plain = np.asarray(hn.kernel_noise(seeds, 8, 2000, 16))
  np.testing.assert_array_equal(z[..., :16], plain)
  cos, sin = z[..., :16].ravel(), z[..., 16:].ravel()
  assert abs(np.corrcoef(cos, sin)[0, 1]) < 1e-2
  counter = hn.counters(jnp.arange(8)[:, None, None], 2000, jnp.arange(2000)[None, :, None],
                        jnp.arange(16)[None, None, :])
  x = np.asarray(hn._lowbias32(hn._lowbias32(counter + seeds[0, 0]) ^ seeds[0, 1]))
  radius = np.sqrt(-2 * np.log(((x >> 16) + 0.5) / 65536.0))      # one radius for both
  np.testing.assert_allclose(np.hypot(cos, sin), radius.ravel(), rtol=1e-5)
  assert abs(sin.mean()) < 6e-3 and abs(sin.std() - 1.0) < 6e-3
  assert abs(stats.kurtosis(sin)) < 0.04 and stats.kstest(sin[::5], "norm").pvalue > 1e-3
  narrow = np.asarray(hn.kernel_noise(seeds, 8, 2000, 17, paired=32))
  np.testing.assert_array_equal(narrow, z[..., :17])
  for bad in (31, 16):
    with pytest.raises(ValueError, match="paired"):
      hn.kernel_noise(seeds, 8, 2000, 17, paired=bad)


def test_wgmma_rollout_draws_its_noise_in_the_kernel_from_seed_words():
  """rollout_sampled given seed words [K, 2] (interpreted) draws each step's noise in the
  kernel: its states match the Python loop of TSinf steps on kernel_noise's draws (float32,
  not rounded to bf16), for ragged rows and vmapped seeds, whose draws do not depend on the
  batch; wrong seed shapes and unknown draws are refused."""
  from dats_jax.models import hashed_noise, wgmma_rollout as wr
  from dats_jax.planning import PlannerConfig
  model, params, norm, x0, acts, _ = _sampled_rollout_case(2, (40, 80), 40)
  packed = wr.pack_rollout(params, norm, 3, model.absolute_targets)
  seeds = hashed_noise.noise_seeds(jax.random.key(5), 2)
  other = hashed_noise.noise_seeds(jax.random.key(6), 2)
  with jax.disable_jit():
    got = wr.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2)
    both = jax.vmap(lambda w: wr.rollout_sampled(packed, x0, acts, w, block_rows=64, slots=2))(
        jnp.stack([other, seeds]))
  ref, _ = _sampled_rollout_reference(model, params, norm, x0, acts,
                                      hashed_noise.kernel_noise(seeds, 5, 40, 3))
  np.testing.assert_allclose(got, ref, rtol=0.02, atol=0.02)
  # Other seed words draw other noise (the first seed of the batch).
  assert float(jnp.max(jnp.abs(got - both[0]))) > 0.05
  np.testing.assert_allclose(both[1], got, rtol=1e-6, atol=1e-6)
  # Drawn while the heads' last product runs (early_draws): the same numbers, bit for bit;
  # so too with the states' buffer row-major instead of in swizzled tiles (the default).
  with jax.disable_jit():
    early = wr.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2,
                               early_draws=True)
    row_major = wr.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2,
                                   swizzled_states=False)
  np.testing.assert_array_equal(early, got)
  np.testing.assert_array_equal(row_major, got)
  with pytest.raises(ValueError, match=r"seed words \[K, 2\] uint32"):
    wr.rollout_sampled(packed, x0, acts, seeds.astype(jnp.int32), block_rows=64)
  with pytest.raises(ValueError, match="draws must be"):
    PlannerConfig(kernel="wgmma-rollout", propagation="tsinf", compute_dtype="bfloat16",
                  draws="numpy")


def test_wgmma_rollout_narrow_padding_matches_a_python_loop():
  """pack_rollout(hidden_multiple=16) pads hidden layers to a multiple of 16 (144 for 130
  units, not 192): each layer's last ring chunk holds 16 rows and is copied and multiplied as
  such, the two heads share one product (64 columns each), operands sit in the 32-byte
  swizzle. Interpreted, its states match the Python loop, with the defaults and with swish
  exact, serial MMAs and piecewise stores (whose last piece is 16 columns); at walker2d sizes
  it pads 200 units to 208 and lowers for CUDA (4 ring slots of 17 chunks, noise drawn after
  the heads or during them, or given). Half chunks, register activations and a narrow H' under 128 are refused."""
  from dats_jax.models import wgmma_rollout as wr
  model, params, norm, x0, acts, eps = _sampled_rollout_case(2, (40, 130), 40)
  packed = wr.pack_rollout(params, norm, 3, model.absolute_targets, hidden_multiple=16)
  # 1 state chunk, 3 chunks for the 144 x 144 layer (64, 64, 16 rows), 3 for both heads.
  assert packed.ring.shape == (2, 7, 64, 144) and wr._step_layout(7, 144)[0] == 1
  ref, _ = _sampled_rollout_reference(model, params, norm, x0, acts,
                                      eps.astype(jnp.bfloat16).astype(jnp.float32))
  with jax.disable_jit():
    got = wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=2)
    plain = wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=3, swish="exact",
                               overlap=False, piecewise=True)
  for variant in (got, plain):
    np.testing.assert_allclose(variant, ref, rtol=0.02, atol=0.02)
  with pytest.raises(ValueError, match="whole chunks with activations='smem'"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, half_chunks=True)
  with pytest.raises(ValueError, match="only from 128"):
    small = dict(model.elite_params(model.init(jax.random.key(0))))
    m2 = DynamicsModel(EnsembleConfig(2, (40, 70), weight_decays=(0, 0, 0)), 3, 2)  # H' 80
    wr.pack_rollout(m2.elite_params(m2.init(jax.random.key(0))), norm, 3, m2.absolute_targets,
                    hidden_multiple=16)
  with pytest.raises(ValueError, match="hidden_multiple must be"):
    wr.pack_rollout(small, norm, 3, model.absolute_targets, hidden_multiple=32)
  walker = DynamicsModel(EnsembleConfig(5, (200, 200, 200, 200)), 17, 6)
  state = walker.init(jax.random.key(0))
  wide = wr.pack_rollout(walker.elite_params(state), state.normalizer, 17,
                         walker.absolute_targets, hidden_multiple=16)
  assert wide.ring.shape == (5, 1 + 3 * 4 + 4, 64, 208)
  from dats_jax.planning import make_model_propagator   # the planner's option reaches the pack
  prop = make_model_propagator(walker, "tsinf", "bfloat16", "wgmma-rollout", hidden_multiple=16)
  assert prop.prepare(state)[2].ring.shape == wide.ring.shape
  assert wr._slots(208, 2, 17, drawn=True) == 4
  for noise, early in ((jnp.zeros((2, 5, 2), jnp.uint32), False),
                      (jnp.zeros((2, 5, 2), jnp.uint32), True),    # drawn during the heads
                      (jnp.zeros((2, 5, 30, 400, 17)), False)):
    call = jax.vmap(lambda x, a, e: wr.rollout_sampled(wide, x, a, e, block_rows=128,
                                                       interpret=False, early_draws=early))
    exported = jax.export.export(jax.jit(call), platforms=["cuda"])(
        jnp.zeros((2, 5, 400, 17)), jnp.zeros((2, 5, 30, 400, 6)), noise)
    assert "mosaic_gpu" in exported.mlir_module()


def test_wgmma_rollout_staggered_halves_match_a_python_loop():
  """rollout_sampled(half_chunks=True, stagger=True) at H' = 256 (one hidden-to-hidden
  layer, 7 chunks, 14 ring halves; 3 steps): the halved ring holds each hidden layer's left halves
  before its right halves and layer 0 and the heads as before, and the interpreted kernel
  rolls the rows as the flax loop does (the products and their order within each
  accumulator are plain half chunks'). Stagger needs half chunks, overlap and H' = 256."""
  from dats_jax.models import wgmma_rollout as wr
  # One 64-row instance a member (60 rows, ragged) and 3 steps keep the interpreter brief; 4
  # slots over 14 ring halves still move each half's slot from step to step.
  model, params, norm, x0, acts, eps = _sampled_rollout_case(2, (100, 250), 60, horizon=3)
  packed = wr.pack_rollout(params, norm, 3, model.absolute_targets)
  assert packed.ring.shape == (2, 7, 64, 256)
  # Ring order: layer 0's halves (0, 1), then the hidden layer's chunks 1-4 left halves, then
  # their right halves, then the two heads' halves.
  order = [wr._half_index(j, q, 7, 256, True) for j in range(7) for q in range(2)]
  assert order == [0, 1, 2, 6, 3, 7, 4, 8, 5, 9, 10, 11, 12, 13]
  plain, staggered = wr.halve_ring(packed.ring), wr.halve_ring(packed.ring, stagger=True)
  np.testing.assert_array_equal(staggered[:, order], plain)
  assert not np.array_equal(staggered, plain)
  ref, _ = _sampled_rollout_reference(model, params, norm, x0, acts,
                                      eps.astype(jnp.bfloat16).astype(jnp.float32))
  with jax.disable_jit():      # op by op, one compute warp group (see the test above)
    got = wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=4, half_chunks=True,
                             stagger=True)
  np.testing.assert_allclose(got, ref, rtol=0.02, atol=0.02)
  # A ring halved beforehand (once per model update, as the propagator's prepare does) rolls
  # the same; one halved for options that stream whole chunks is refused.
  with jax.disable_jit():
    pre = wr.rollout_sampled(packed._replace(ring=staggered), x0, acts, eps, block_rows=64,
                             slots=4, half_chunks=True, stagger=True, halved=True)
  np.testing.assert_array_equal(pre, got)
  with pytest.raises(ValueError, match="halved ring"):
    wr.rollout_sampled(packed._replace(ring=staggered), x0, acts, eps, block_rows=64,
                       half_chunks=False, halved=True)
  # stagger="across": each layer's right half's swish during the next layer's first two
  # chunks, so with two hidden-to-hidden layers both the layer-0 and the hidden-to-hidden
  # boundaries are crossed; the same products in the same order as plain stagger, so the same
  # states, bit for bit.
  deep, dparams, dnorm, dx0, dacts, deps = _sampled_rollout_case(2, (100, 250, 250), 60,
                                                                 horizon=3)
  dpacked = wr.pack_rollout(dparams, dnorm, 3, deep.absolute_targets)
  dref, _ = _sampled_rollout_reference(deep, dparams, dnorm, dx0, dacts,
                                       deps.astype(jnp.bfloat16).astype(jnp.float32))
  with jax.disable_jit():
    across = wr.rollout_sampled(dpacked, dx0, dacts, deps, block_rows=64, slots=4,
                                half_chunks=True, stagger="across")
    plain_stagger = wr.rollout_sampled(dpacked, dx0, dacts, deps, block_rows=64, slots=4,
                                       half_chunks=True, stagger=True)
  np.testing.assert_allclose(across, dref, rtol=0.02, atol=0.02)
  np.testing.assert_array_equal(across, plain_stagger)
  with pytest.raises(ValueError, match="stagger False, True or 'across'"):
    wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, half_chunks=True, stagger="both")
  for options in (dict(half_chunks=False), dict(half_chunks=True, overlap=False)):
    with pytest.raises(ValueError, match="staggers a layer's swish"):
      wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, stagger=True, **options)
  # By default (both None) the kernel staggers half chunks where that applies, H' = 256 with
  # smem activations and overlapping MMAs, and streams whole chunks elsewhere.
  assert wr.chunk_options(256) == (True, True)
  assert wr.chunk_options(128) == wr.chunk_options(256, overlap=False) == (False, False)
  assert wr.chunk_options(256, "registers") == (False, False)
  assert wr.chunk_options(256, stagger="across") == (True, "across")
  assert wr.chunk_options(256, half_chunks=True) == (True, False)
  with jax.disable_jit():
    default = wr.rollout_sampled(packed, x0, acts, eps, block_rows=64, slots=4)
  np.testing.assert_array_equal(default, got)
  narrow = wr.pack_rollout(*_sampled_rollout_case(2, (40, 80), 60)[1:3], 3,
                           model.absolute_targets)
  with pytest.raises(ValueError, match=r"padded to 256 \(here 128\)"):
    wr.rollout_sampled(narrow, x0, acts, eps, block_rows=64, half_chunks=True, stagger=True)


def test_wgmma_rollout_kernel_lowers_for_a_gpu():
  """At the paper's walker2d sizes the whole-horizon kernel lowers through Mosaic GPU for CUDA
  from this CPU with one and two compute warp groups (221 KiB of shared memory at 128 rows with
  3 ring slots, under the 227 KiB limit), vmapped over seeds as the planner calls it; also
  with the activations kept in registers (the interpreter cannot run register operands), and
  by default (swish through tanh, overlapping chunk MMAs) and with swish exact, serial MMAs,
  the state read from shared memory each step and the activations stored 64 columns at a
  time."""
  from dats_jax.models import wgmma_rollout as wr
  model = DynamicsModel(EnsembleConfig(5, (200, 200, 200, 200)), 17, 6)
  state = model.init(jax.random.key(0))
  packed = wr.pack_rollout(model.elite_params(state), state.normalizer, 17,
                           model.absolute_targets)
  assert packed.ring.shape == (5, 1 + 3 * 4 + 2, 64, 256)
  assert wr._shared_bytes(256, 2, 3) <= wr._SHARED_MEMORY_BYTES < wr._shared_bytes(256, 2, 4)
  # Activations kept in registers (the next layer's A operand) free 64 KiB at 128 rows: 5 slots.
  assert wr._slots(256, 2, 15, "registers") == 5
  # Half-width chunks: 6 slots of 16 KiB in the 3 slots' room at 128 rows; at 64 rows 9 fit,
  # but 6 divide the 30 ring chunks of a step.
  assert wr._slots(256, 2, 15, "smem", 2) == 6 and wr._slots(256, 1, 15, "smem", 2) == 6
  assert wr._shared_bytes(256, 2, 6, "smem", 2) == wr._shared_bytes(256, 2, 3)
  for rows, activations, plain, halves in ((64, "smem", False, False),
                                           (128, "smem", False, False),
                                           (128, "registers", False, False),
                                           (128, "smem", True, False),
                                           (128, "registers", True, False),
                                           (128, "smem", False, True),
                                           (128, "smem", False, "staggered"),
                                           (128, "smem", False, "across")):
    # "plain": swish exact, serial MMAs, the state from shared memory, piecewise stores.
    call = jax.vmap(lambda x, a, e: wr.rollout_sampled(
        packed, x, a, e, block_rows=rows, activations=activations, interpret=False,
        half_chunks=bool(halves),
        stagger={"staggered": True, "across": "across"}.get(halves, False),
        **({} if not plain else dict(swish="exact", overlap=False, state_in="smem",
                                     piecewise=True))))
    exported = jax.export.export(jax.jit(call), platforms=["cuda"])(
        jnp.zeros((2, 5, 400, 17)), jnp.zeros((2, 5, 30, 400, 6)), jnp.zeros((2, 5, 30, 400, 17)))
    assert "mosaic_gpu" in exported.mlir_module()
  # The noise drawn in the kernel from seed words (iota, integer hashing, log, cos in the
  # WGMMA layout), with the default staggered halves and with whole chunks, after the heads'
  # products or while the last one runs (early_draws), the two compute warp groups taking turns
  # to issue their products' MMAs (pingpong) or not.
  for chunks in ({}, {"half_chunks": False}, {"early_draws": True, "pingpong": True},
                 {"half_chunks": False, "early_draws": True, "pingpong": True}):
    call = jax.vmap(lambda x, a, w: wr.rollout_sampled(packed, x, a, w, block_rows=128,
                                                       interpret=False, **chunks))
    exported = jax.export.export(jax.jit(call), platforms=["cuda"])(
        jnp.zeros((2, 5, 400, 17)), jnp.zeros((2, 5, 30, 400, 6)), jnp.zeros((2, 5, 2), jnp.uint32))
    assert "mosaic_gpu" in exported.mlir_module()


def test_rollout_kernel_matches_a_python_loop_of_the_ensemble_mean():
  """fused_rollout.rollout_expectation (interpreted) against E steps of the flax ensemble in a loop,
  with a normaliser, an absolute target dimension and rows that do not fill a block."""
  from dats_jax.models import fused_rollout
  from dats_jax.models.dynamics import Normalizer
  model = DynamicsModel(EnsembleConfig(5, (20, 40), weight_decays=(0, 0, 0),
                                       absolute_target_dims=(1,)), 3, 2)
  state = model.init(jax.random.key(0))
  state = state._replace(normalizer=Normalizer(jnp.array([0.5, -1.0, 2.0, 0.3, 0.1]),
                                               jnp.array([2.0, 0.5, 1.5, 3.0, 1.0])))
  params = model.elite_params(state)
  h, r = 6, 37
  x0 = jax.random.normal(jax.random.key(1), (r, 3))
  acts = jax.random.uniform(jax.random.key(2), (h, r, 2), minval=-1, maxval=1)
  packed = fused_rollout.pack_rollout(params, state.normalizer, 3, model.absolute_targets,
                                      "float32")
  got = fused_rollout.rollout_expectation(packed, x0, acts, block_rows=16)
  s, ref = x0, []
  for t in range(h):
    x = model.inputs(s, acts[t])
    mean, _ = model.apply(params, state.normalizer,
                          jnp.broadcast_to(x, (params["max_logvar"].shape[0],) + x.shape))
    s = model.from_targets(s, mean).mean(0)
    ref.append(s)
  assert got.shape == (h, r, 3)
  np.testing.assert_allclose(got, jnp.stack(ref), rtol=1e-5, atol=1e-5)
  with pytest.raises(ValueError, match="block_rows"):
    fused_rollout.rollout_expectation(packed, x0, acts, block_rows=24)


def test_sampled_rollout_kernel_matches_a_python_loop_of_each_member():
  """fused_rollout.rollout_sampled (interpreted) against TSinf steps of the flax ensemble in a loop:
  member k's rows sample its own Gaussian with the given noise (log-variance bounds included,
  both bounds active), a normaliser, an absolute target dimension, ragged rows, H = 5."""
  from dats_jax.models import fused_rollout
  model, params, norm, x0, acts, eps = _sampled_rollout_case(4, (20, 24, 40), 21)
  k, h, r = 4, 5, 21
  packed = fused_rollout.pack_rollout(params, norm, 3, model.absolute_targets, "float32")
  got = fused_rollout.rollout_sampled(packed, x0, acts, eps, block_rows=16)
  ref, spread = _sampled_rollout_reference(model, params, norm, x0, acts, eps)
  assert float(spread.max()) > -1.5 and float(spread.min()) < -2.5   # both bounds bend
  assert got.shape == (k, h, r, 3)
  np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-5)


def test_packed_bf16_swish_emulation_is_swish_to_bf16_rounding():
  """The interpreter's stand-in for swish="tanh-bf16" (t = h / 2 in bf16, tanh and t tanh t + t
  each rounded to bf16): for h >= 0 within 3 bf16 steps of swish; below, t (1 + tanh t)
  cancels, and the error is up to |t| times tanh's bf16 step near -1 (2^-8): 0.007 at h = -7,
  where swish is -0.0064 (the float32 "tanh" form's approximate tanh, about 2^-11 off, has a
  quarter of that)."""
  from dats_jax.models import fused_wgmma
  h = jnp.linspace(-12.0, 12.0, 4001)
  got = fused_wgmma.swish_function("tanh-bf16", interpret=True)(h / 2)   # of t = h / 2
  assert got.dtype == jnp.bfloat16
  want = h / (1.0 + jnp.exp(-h))
  err = jnp.abs(got.astype(jnp.float32) - want)
  pos = h >= 0
  assert float(jnp.max((err / jnp.maximum(want, 0.05))[pos])) < 3 * 2.0 ** -8
  assert bool(jnp.all(err[~pos] <= jnp.abs(h[~pos]) / 2 * 2.0 ** -8 + 1e-3))
  assert float(err[~pos].max()) > 2e-3    # the cancellation is there (the bound is not loose)
  assert fused_wgmma.swish_function("tanh", interpret=True) is fused_wgmma.SWISH["tanh"]


def _play_turns(products, slots, steps, hand_over):
  """The ring and the turns of the whole-horizon kernels played out step by step in Python:
  the copy warp group loads the ring chunks in order, chunk g into slot g mod ``slots`` once
  both compute warp groups have released chunk g - slots; warp group 0 takes product p's turn
  once warp group 1 has handed over product p - 1, warp group 1 once warp group 0 has handed
  over product p; each issues its product's chunks in order as they load, releases a chunk
  once it has issued the next (the overlapping MMAs) or the product ends, and hands over after
  position ``hand_over(chunks, slots)``. ``products``: ring chunks of a step's products.
  True when both warp groups finish, False when no one can move."""
  sizes = [n for _ in range(steps) for n in products]
  starts = [sum(sizes[:p]) for p in range(len(sizes))]
  total = sum(sizes)
  loaded = 0                              # chunks loaded so far (in ring order)
  released = [set(), set()]
  handed = [-1, -1]                       # the last product each warp group handed over
  at = [(0, 0), (0, 0)]                   # (product, position) each warp group is at
  while at[0][0] < len(sizes) or at[1][0] < len(sizes):
    moved = False
    while loaded < total and (loaded < slots or all(loaded - slots in r for r in released)):
      loaded, moved = loaded + 1, True
    for w in (0, 1):
      p, n = at[w]
      if p >= len(sizes):
        continue
      turn = handed[1] >= p - 1 if w == 0 else handed[0] >= p
      g = starts[p] + n
      if not turn or g >= loaded:
        continue
      if n:                               # issuing chunk n releases chunk n - 1
        released[w].add(g - 1)
      if n == hand_over(sizes[p], slots):
        handed[w] = p
      if n + 1 == sizes[p]:               # the product ends: its last chunk is released too
        released[w].add(g)
        at[w] = (p + 1, 0)
      else:
        at[w] = (p, n + 1)
      moved = True
    if not moved:
      return False
  return True


def test_compute_warp_groups_taking_turns_never_stall_on_the_ring():
  """warp_groups.hand_over_after, played out against the ring (_play_turns): the products
  of the bf16 kernel's steps at walker2d sizes (layer 0, 3 hidden layers and 2 heads, in half
  chunks: 2, 8, 8, 8, 2, 2 with 6 slots; whole: 1, 4, 4, 4, 1, 1 with 3) and the fp8 kernel's
  (2 chunks a product, 2 slots) finish for every slot count from 2 to 8, where handing over
  after a product's last chunk, as at 1c4d80c, stalls once a product has more chunks than
  there are slots."""
  from dats_jax.models.warp_groups import hand_over_after
  last = lambda chunks, slots: chunks - 1          # noqa: E731
  for products in ((2, 8, 8, 8, 2, 2), (1, 4, 4, 4, 1, 1), (2, 2, 2, 2, 2), (1, 3, 1)):
    for slots in range(2, 9):
      assert _play_turns(products, slots, 3, hand_over_after), (products, slots)
      assert _play_turns(products, slots, 3, last) == (max(products) <= slots), (products, slots)
