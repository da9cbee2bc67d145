"""The whole-horizon TSinf kernel on fp8 operands (dats_jax.models.fp8_rollout): interpreted
against the XLA layers' fp8 emulation, lowered for CUDA, and planned with."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax.models import (DynamicsModel, EnsembleConfig, ensemble, fp8_rollout, hashed_noise,
                             poly_swish)
from dats_jax.models.dynamics import Normalizer
from dats_jax.planning import PlannerConfig, make_model_planner, make_model_propagator


def _case(members=2, hidden=(40, 40), rows=64, horizon=3, obs=3):
  """A TSinf problem with biases on every layer, log-variances bending both bounds, a
  normaliser and an absolute target (dim 0): (model, params, normaliser, x0, actions, seeds)."""
  model = DynamicsModel(EnsembleConfig(members, hidden, weight_decays=(0,) * (len(hidden) + 1),
                                       absolute_target_dims=(0,)), obs, 2)
  params = dict(model.elite_params(model.init(jax.random.key(0))))
  keys = iter(jax.random.split(jax.random.key(1), 16))
  for name in [n for n in params if n.startswith("layer_")] + ["output"]:
    b = params[name]["bias"]
    params[name] = {**params[name], "bias": 0.3 * jax.random.normal(next(keys), b.shape)}
  out = params["output"]
  params["output"] = {**out, "bias": out["bias"].at[..., obs:obs + 3].add(
      jnp.array([-5.0, -2.0, 5.0]))}
  norm = Normalizer(jax.random.normal(next(keys), (obs + 2,)),
                    jnp.exp(0.3 * jax.random.normal(next(keys), (obs + 2,))))
  x0 = jax.random.normal(next(keys), (members, rows, obs))
  acts = jax.random.uniform(next(keys), (members, horizon, rows, 2), minval=-1, maxval=1)
  seeds = hashed_noise.noise_seeds(next(keys), members)
  return model, params, norm, x0, acts, seeds


def _loop(model, params, norm, x0, acts, seeds, dtype, paired=None):
  """TSinf steps of the flax ensemble in a Python loop, member k on its rows, with the
  kernel's draws (hashed_noise.kernel_noise; ``paired``: its paired draws over that many
  columns) -> [K, H, R, S]."""
  eps = hashed_noise.kernel_noise(seeds, acts.shape[1], x0.shape[1], x0.shape[2], paired)
  x, out = x0, []
  with jax.default_matmul_precision("highest"):
    for t in range(acts.shape[1]):
      mean, logvar = model.apply(params, norm, model.inputs(x, acts[:, t]), dtype)
      x = model.from_targets(x, mean + jnp.exp(0.5 * logvar) * eps[:, t])
      out.append(x)
  return jnp.stack(out, axis=1)


@pytest.mark.parametrize("hidden,stagger,options", [
    ((40, 40), True, {"copy_draws": True}), ((150, 60), True, {}),
    ((150, 60), False, {"state_columns": 32}),
    ((150, 60), False, {"halved_bias": False, "clip": True}),   # the kernel before 2026-12-25
    ((150, 60), True, {"swish": "tanh-f16"}),
    ((150, 60), False, {"swish": "half-poly"}),   # H' 256: tanh, then the polynomial
    ((150, 60), False, {"hidden_multiple": 32}),  # H' 160: chunks of 128 and 32 inputs
    ((40, 40), False, {"paired_draws": True})])   # a cosine and a sine a hash
def test_fp8_kernel_computes_what_the_xla_layers_fp8_emulation_does(hidden, stagger, options):
  """Interpreted, with one compute warp group on each 64 of 128 rows (two instances a member)
  and 2 ring slots (a step's chunks in turn), staggered (H' 256: two column blocks a layer,
  the first's swish beside the second's MMAs, two activation buffers) or not: the kernel's
  states are the flax ensemble's run with float8_e4m3fn operands
  (the XLA layers' emulation) to float32 rounding, at every step, a hundredth of that
  emulation's distance from float32 at most; and the fp8 states are no float32 states. (Two
  compute warp groups, 128 rows, stall in the interpreter on this 2-core machine: three host
  threads block on barriers inside XLA calls; they are checked by lowering, below.)"""
  model, params, norm, x0, acts, seeds = _case(hidden=hidden, rows=128)
  options = dict(options)
  columns = options.pop("state_columns", 64)
  multiple = options.pop("hidden_multiple", 128)
  packed = fp8_rollout.pack(params, norm, 3, model.absolute_targets, state_columns=columns,
                            hidden_multiple=multiple)
  wide = multiple * -(-max(hidden) // multiple)
  assert packed.ring.dtype == jnp.float8_e4m3fn
  assert packed.ring.shape == (2, len(hidden) * -(-wide // 128), wide, 128)   # layer 0 resident
  assert packed.first.shape == (2, wide, columns) and packed.consts.shape == (2, 7, columns)
  with jax.disable_jit():
    got = fp8_rollout.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2,
                                      stagger=stagger, **{"swish": "exact", **options})
  paired = fp8_rollout.drawn_columns(3, columns) if options.get("paired_draws") else None
  emulated = _loop(model, params, norm, x0, acts, seeds, "float8_e4m3fn", paired)
  full = _loop(model, params, norm, x0, acts, seeds, "float32", paired)
  assert got.shape == full.shape
  for t in range(acts.shape[1]):
    off = float(jnp.max(jnp.abs(got[:, t] - emulated[:, t])))
    fp8 = float(jnp.max(jnp.abs(emulated[:, t] - full[:, t])))
    if options.get("swish") in ("tanh-f16", "half-poly"):
      # t and tanh(t) rounded to float16 before the fp8 rounding: a few fp8 roundings flip
      # (interpreted: 0.76 of fp8's distance from float32 off the emulation after a step),
      # and the states stay as far from float32 as the emulation's (1.00 times after a step)
      gap = float(jnp.max(jnp.abs(got[:, t] - full[:, t])))
      assert off < fp8 and gap < 1.5 * fp8, (t, off, gap, fp8)
    else:
      assert off < 0.01 * fp8, (t, off, fp8)
  assert float(jnp.max(jnp.abs(got - full))) > 1e-3


@pytest.mark.parametrize("ablation,activation", [("linear", lambda h: h),
                                                  ("zero", jnp.zeros_like)])
def test_ablations_compute_the_mlp_with_their_activation(monkeypatch, ablation, activation):
  """The kernel's timing ablations, swish "linear" (no activation) and "zero" (every
  activation 0): interpreted, the states are the flax ensemble's with swish replaced by the
  identity or by 0, on fp8 operands, to a hundredth of that emulation's distance from
  float32 after each step (to float32 rounding where every activation is 0), and not the swish
  ensemble's (so each ablation changes the activation and nothing else). The planner does
  not take them."""
  model, params, norm, x0, acts, seeds = _case(rows=64, horizon=2)
  packed = fp8_rollout.pack(params, norm, 3, model.absolute_targets)
  with jax.disable_jit():
    got = fp8_rollout.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2,
                                      swish=ablation)
  with_swish = _loop(model, params, norm, x0, acts, seeds, "float8_e4m3fn")
  monkeypatch.setattr(ensemble.nn, "swish", activation)
  emulated = _loop(model, params, norm, x0, acts, seeds, "float8_e4m3fn")
  full = _loop(model, params, norm, x0, acts, seeds, "float32")
  for t in range(acts.shape[1]):
    off = float(jnp.max(jnp.abs(got[:, t] - emulated[:, t])))
    fp8 = float(jnp.max(jnp.abs(emulated[:, t] - full[:, t])))
    assert off <= 0.01 * fp8 + 1e-5, (t, off, fp8)
  assert float(jnp.max(jnp.abs(got - with_swish))) > 0.1
  assert ablation in fp8_rollout.SWISH_FP8_KERNEL and ablation not in fp8_rollout.SWISH_FP8


@pytest.mark.parametrize("stagger,options", [(False, {}), (True, {"carry_state": True}),
                                             (False, {"live_hidden": 40, "narrow_sample": True})])
def test_carried_states_and_early_draws_change_no_number(stagger, options):
  """Interpreted at 64 rows (one instance a member), 32 state columns, all drawn for the 17
  state dimensions (where fewer are drawn the states are not carried: the fp8 operand's
  tiles cannot be sliced): the kernel with its states carried in registers from step to
  step (``carry_state``: the next step's layer-0 operand written with the states) and its
  noise drawn while the last hidden layer multiplies (``early_draws``), both the kernel's
  default unstaggered, returns the very states of the kernel without them, and the draws do
  reach the states (another seed moves them). So do each layer's swish computed for its 40
  units alone (``live_hidden``), the padding up to 128 stored as zeros (fewer live columns
  than units would change them), and the sample computed for 24 of the 32 drawn columns
  (``narrow_sample``), to float32 rounding: XLA's CPU code at the tests' optimisation level
  0 rounds some of a [64, 24] array's transcendentals otherwise than a [64, 32] one's (at
  its default level they are the same to the bit)."""
  model, params, norm, x0, acts, seeds = _case(rows=64, horizon=2, obs=17)
  packed = fp8_rollout.pack(params, norm, 17, model.absolute_targets, state_columns=32)
  run = lambda seeds, **kw: fp8_rollout.rollout_sampled(  # noqa: E731
      packed, x0, acts, seeds, block_rows=64, slots=2, stagger=stagger, swish="exact", **kw)
  with jax.disable_jit():
    plain = run(seeds, carry_state=False, early_draws=False)
    got = run(seeds, **options)
    other = None if stagger else run(seeds ^ jnp.uint32(1), **options)
    cut = run(seeds, live_hidden=24) if "live_hidden" in options else None
  if options.get("narrow_sample"):
    np.testing.assert_allclose(np.asarray(got), np.asarray(plain), rtol=1e-6, atol=1e-6)
  else:
    np.testing.assert_array_equal(np.asarray(got), np.asarray(plain))
  assert cut is None or float(jnp.max(jnp.abs(cut - got))) > 1e-3
  assert other is None or float(jnp.max(jnp.abs(other - got))) > 1e-3
  with pytest.raises(ValueError, match="early"):
    fp8_rollout.rollout_sampled(packed, x0, acts, seeds, stagger=True, early_draws=True)


def test_candidate_layout_is_the_row_layout_permuted():
  """The candidate layout (``candidates=True``: one action row a candidate, copied by the
  kernel to each of its Q rows): interpreted at 64 rows (16 candidates a block, Q 4), 12
  candidates (padded to 16), it returns exactly the states of the row layout given the same
  start states flattened and the actions repeated Q times, the same draws included; the row
  order it uses is the one a Python loop writes down; Q that leave no whole tile of 8 action
  rows are refused."""
  model, params, norm, _, _, seeds = _case(horizon=3)
  packed = fp8_rollout.pack(params, norm, 3, model.absolute_targets, state_columns=32,
                            hidden_multiple=32)
  n, q, h = 12, 4, 2
  kx, ka = jax.random.split(jax.random.key(7))
  x0 = jax.random.normal(kx, (2, n, q, 3))
  acts = jax.random.uniform(ka, (2, h, n, 2), minval=-1, maxval=1)
  with jax.disable_jit():
    got = fp8_rollout.rollout_sampled(packed, x0, acts, seeds, block_rows=64, slots=2,
                                      swish="exact", candidates=True)
    rows = fp8_rollout.rollout_sampled(packed, x0.reshape(2, n * q, 3),
                                       jnp.repeat(acts, q, axis=2), seeds, block_rows=64,
                                       slots=2, swish="exact")
  assert got.shape == (2, h, n, q, 3)
  np.testing.assert_array_equal(np.asarray(got), np.asarray(rows).reshape(2, h, n, q, 3))
  laid = np.asarray(fp8_rollout.to_candidate_rows(x0, 64))
  per = 64 // q
  want = np.zeros((16 * q, 3), np.float32)
  for cand in range(n):
    for j in range(q):
      want[(cand // per) * 64 + j * per + cand % per] = np.asarray(x0[1, cand, j])
  np.testing.assert_array_equal(laid[1], want)
  np.testing.assert_array_equal(
      np.asarray(fp8_rollout.from_candidate_rows(jnp.asarray(laid), n, q, 64)), np.asarray(x0))
  assert fp8_rollout.candidate_layout_fits(4, 128) and fp8_rollout.candidate_layout_fits(16, 128)
  assert not fp8_rollout.candidate_layout_fits(16, 64)
  assert not fp8_rollout.candidate_layout_fits(3, 96)
  with pytest.raises(ValueError, match="candidate layout"):
    fp8_rollout.rollout_sampled(packed, jnp.zeros((2, 4, 16, 3)), jnp.zeros((2, h, 4, 2)), seeds,
                                block_rows=64, candidates=True)


def test_actions_shared_by_the_members_fold_with_vmapped_seeds():
  """The candidate layout with actions [1, H, N, A] (one operand for every member: member k
  reads operand k // K), vmapped over 2 seeds (the vmap folds into the member axis, so member
  k of seed b reads operand b): interpreted, each seed's states are its own call's (which
  are those of the actions broadcast to every member: the propagator's test below)."""
  model, params, norm, _, _, seeds = _case(horizon=2)
  packed = fp8_rollout.pack(params, norm, 3, model.absolute_targets, state_columns=32,
                            hidden_multiple=32)
  n, q, h = 12, 4, 2
  x0 = jax.random.normal(jax.random.key(7), (2, 2, n, q, 3))                   # [B, K, N, Q, S]
  acts = jax.random.uniform(jax.random.key(8), (2, 1, h, n, 2), minval=-1, maxval=1)
  words = jnp.stack([seeds, seeds ^ jnp.uint32(5)])
  roll = lambda x, a, w: fp8_rollout.rollout_sampled(  # noqa: E731
      packed, x, a, w, block_rows=64, slots=2, swish="exact", candidates=True)
  with jax.disable_jit():
    both = np.asarray(jax.vmap(roll)(x0, acts, words))
    for b in range(2):
      np.testing.assert_array_equal(both[b], np.asarray(roll(x0[b], acts[b], words[b])))
  assert float(np.max(np.abs(both[0] - both[1]))) > 1e-3


def test_propagator_rolls_shared_actions_in_the_candidate_layout_as_in_rows():
  """make_model_propagator(..., candidate_actions=True)'s rollout, given each candidate's
  actions once ([H, N, 1, A]) for 8 particles over 2 members (4 rows a candidate a member;
  one action operand for both members), returns exactly what the row layout returns for the
  actions broadcast to every particle (interpreted, 64 rows). Actions shared by the members
  outside the candidate layout are refused."""
  model = DynamicsModel(EnsembleConfig(2, (16,), weight_decays=(0, 0)), 3, 2)
  state = model.init(jax.random.key(0))
  n, p, h = 6, 8, 2
  obs = jax.random.normal(jax.random.key(1), (n, p, 3))
  shared = jax.random.uniform(jax.random.key(2), (h, n, 1, 2), minval=-1, maxval=1)
  got = {}
  for on in (False, True):
    prop = make_model_propagator(model, "tsinf", "float8_e4m3fn", "wgmma-rollout",
                                 block_rows=64, swish="exact", candidate_actions=on)
    acts = shared if on else jnp.broadcast_to(shared, (h, n, p, 2))
    with jax.disable_jit():
      got[on] = np.asarray(prop.rollout(jax.random.key(3), state, obs, acts))
  assert got[True].shape == (h, n, p, 3)
  np.testing.assert_array_equal(got[True], got[False])
  packed = prop.prepare(state)[2]
  with pytest.raises(ValueError, match="shared by all in the candidate layout"):
    fp8_rollout.rollout_sampled(packed, jnp.zeros((2, 64, 3)), jnp.zeros((1, h, 64, 2)),
                                jnp.zeros((2, 2), jnp.uint32))


def test_action_operand_packings_write_the_same_bytes():
  """The kernel's action operand written an fp8 at a time ("pad") and four to a uint32 word
  ("words"): byte for byte the same, normalised by each member's own mean and scale, rounded
  with saturation (a huge action clips to fp8's largest, not inf), zero in the padded rows and
  columns; an unknown packing is refused."""
  keys = jax.random.split(jax.random.key(5), 3)
  acts = jax.random.uniform(keys[0], (2, 3, 70, 5), minval=-2, maxval=2).at[0, 0, 0, 0].set(1e6)
  mean, inv = jax.random.normal(keys[1], (2, 5)), jnp.exp(jax.random.normal(keys[2], (2, 5)))
  pad = np.asarray(fp8_rollout.action_operand(acts, mean, inv, 128, "pad"))
  words = np.asarray(fp8_rollout.action_operand(acts, mean, inv, 128, "words"))
  assert pad.shape == words.shape == (2, 3, 128, fp8_rollout.ACTIONS8)
  assert np.array_equal(pad.view(np.uint8), words.view(np.uint8))
  want = np.asarray((acts - mean[:, None, None]) * inv[:, None, None], np.float32)
  got = pad.astype(np.float32)
  assert got[0, 0, 0, 0] == float(jnp.finfo(jnp.float8_e4m3fn).max)
  np.testing.assert_allclose(got[:, :, :70, :5].ravel()[1:], want.ravel()[1:], rtol=0.07,
                             atol=2e-3)
  assert not got[:, :, 70:].any() and not got[..., 5:].any()
  with pytest.raises(ValueError, match="pad or words"):
    fp8_rollout.action_operand(acts, mean, inv, 128, "bytes")


def test_polynomial_swish_stays_within_float16_of_swish():
  """poly-f16's arithmetic (float16 FMAs, emulated) against swish(h) = h / (1 + e^-h) in
  float64 at h = 2t: within 4e-3 for |t| < 1 and 0.5% relative where |swish| > 0.5 (the
  float16 grid's own rounding there is 0.05% to 0.1%; fp8 keeps 6%), within 8e-3 anywhere
  up to |t| = 12 (float16's spacing at 24 is 1.6e-2), no mean bias over |t| < 4, and past
  the bound under half fp8's smallest subnormal (2^-10), so that fp8 rounds it to 0 as it
  does swish there; the fitted coefficients are float16 values. A wrong coefficient or a
  dropped term breaks it."""
  c = poly_swish.coefficients()
  assert len(c) == poly_swish.DEGREE + 1
  assert all(float(np.float16(x)) == x for x in c)
  t = np.linspace(-12.0, 12.0, 96001).astype(np.float32)
  got = np.asarray(poly_swish.swish_emulated(jnp.asarray(t)), np.float64)
  h = 2.0 * t.astype(np.float64)
  want = h / (1.0 + np.exp(-h))
  err = np.abs(got - want)
  assert err[np.abs(t) < 1].max() < 4e-3 and err.max() < 8e-3
  big = np.abs(want) > 0.5
  assert (err[big] / np.abs(want[big])).max() < 5e-3
  assert abs(np.mean((got - want)[np.abs(t) < 4])) < 5e-4
  assert np.abs(got[t < -poly_swish.BOUND]).max() < 2.0 ** -10


def test_fp8_kernel_lowers_for_cuda_at_walker2d_sizes():
  """The kernel at the paper's walker2d sizes (H' 256: 8 ring chunks of 32 KiB a step) lowers
  through Mosaic GPU for CUDA from this CPU, vmapped over seeds as the planner calls it, at 64
  and 128 rows: fp8 wgmma with K-major B operands through transposed views, fp8 stores to
  the 32-, 64- and 128-byte swizzles; staggered (two activation buffers) and not, and with
  swish on float16 pairs (whose conversion to fp8 pairs Mosaic GPU has) with the compute warp
  groups taking turns (also unstaggered: the default there) and the copy warp group drawing
  the noise (two compute warp groups stall in the interpreter here: only lowered), and packed
  with 32 state columns. Unstaggered, at 128 rows 3 slots fit (204.5 KiB) but 2, which divide
  a step's 8 chunks, are taken (faster on an H100); with 32 state columns 4 fit, and 2 are
  taken (4 were no faster on an H200); staggered only 2 fit; at 64 rows 4."""
  model = DynamicsModel(EnsembleConfig(5, (200,) * 4), 17, 6)
  state = model.init(jax.random.key(0))
  packed = fp8_rollout.pack(model.elite_params(state), state.normalizer, 17,
                            model.absolute_targets)
  assert packed.ring.shape == (5, 8, 256, 128)
  assert fp8_rollout._slots(256, 2, 8, stagger=True) == 2 and fp8_rollout._slots(256, 1, 8) == 4
  assert fp8_rollout._slots(256, 2, 8) == 2
  assert fp8_rollout._slots(256, 2, 9) == 3    # none divides 9: the most that fit
  assert fp8_rollout._slots(256, 2, 9, stagger=True) == 2
  bytes_ = fp8_rollout._shared_bytes
  assert bytes_(256, 2, 3) <= fp8_rollout._SHARED_MEMORY_BYTES < bytes_(256, 2, 4)
  assert (bytes_(256, 2, 2, stagger=True) <= fp8_rollout._SHARED_MEMORY_BYTES
          < bytes_(256, 2, 3, stagger=True))
  assert bytes_(256, 2, 2, stagger=True, copy_columns=32) <= fp8_rollout._SHARED_MEMORY_BYTES
  # 32 state columns leave room for 4 slots (two layers of the ring) unstaggered; 2 are
  # taken at 128 rows all the same (4 were no faster on an H200)
  assert bytes_(256, 2, 4, state_columns=32) <= fp8_rollout._SHARED_MEMORY_BYTES
  assert fp8_rollout._slots(256, 2, 8, state_columns=32) == 2
  assert fp8_rollout._slots(256, 1, 8, state_columns=32) == 4
  narrow = fp8_rollout.pack(model.elite_params(state), state.normalizer, 17,
                            model.absolute_targets, state_columns=32)
  assert narrow.first.shape == (5, 256, 32) and narrow.ring.shape == packed.ring.shape
  # hidden layers padded to 224 (the narrow layout: the 32-byte swizzle, N 224, K 128 + 96)
  slim = fp8_rollout.pack(model.elite_params(state), state.normalizer, 17,
                          model.absolute_targets, state_columns=32, hidden_multiple=32)
  assert slim.ring.shape == (5, 8, 224, 128) and fp8_rollout.chunk_widths(224) == [128, 96]
  assert fp8_rollout.layout_bytes(224) == 32 and fp8_rollout.layout_bytes(256) == 128
  both = {"carry_state": True, "early_draws": True, "paired_draws": True, "live_hidden": 200,
          "narrow_sample": True}
  for rows, stagger, swish, turns, p, swizzle, more in (
      (64, True, "tanh", None, packed, None, {}), (128, True, "tanh", None, packed, None, {}),
      (128, False, "tanh", None, packed, None, {}),
      (128, True, "tanh-f16", True, packed, None, {}),
      (128, False, "half-poly", None, packed, None, {}),
      (128, False, "tanh", None, narrow, None, {}), (128, False, "tanh", None, slim, None, {}),
      (128, False, "tanh", None, narrow, 32, {}),
      (128, False, "zero", None, slim, None, {}),   # the ablation's zeros laid out, not a splat
      (128, False, "tanh", None, slim, None, both)):  # carried, early, paired, live, narrow
    call = jax.vmap(lambda p, x, a, s, rows=rows, stagger=stagger, swish=swish, turns=turns,
                    swizzle=swizzle, more=more:
                    fp8_rollout.rollout_sampled(p, x, a, s, block_rows=rows, stagger=stagger,
                                                swish=swish, interpret=False, pingpong=turns,
                                                copy_draws=turns is True, swizzle=swizzle,
                                                **more),
                    in_axes=(None, 0, 0, 0))
    exported = jax.export.export(jax.jit(call), platforms=["cuda"])(
        p, jnp.zeros((2, 5, 2000, 17)), jnp.zeros((2, 5, 30, 2000, 6)),
        jnp.zeros((2, 5, 2), jnp.uint32))
    assert "mosaic_gpu" in exported.mlir_module()
  # the candidate layout: 500 candidates of 4 rows a member, 32 a block, actions copied 4
  # times, one action operand for the 5 members of each of the 2 vmapped seeds (as planned)
  call = jax.vmap(lambda x, a, s: fp8_rollout.rollout_sampled(
      slim, x, a, s, interpret=False, candidates=True), in_axes=(0, 0, 0))
  exported = jax.export.export(jax.jit(call), platforms=["cuda"])(
      jnp.zeros((2, 5, 500, 4, 17)), jnp.zeros((2, 1, 30, 500, 6)),
      jnp.zeros((2, 5, 2), jnp.uint32))
  assert "mosaic_gpu" in exported.mlir_module()
  assert exported.out_avals[0].shape == (2, 5, 30, 500, 4, 17)


def test_fp8_kernel_refuses_what_it_cannot_run():
  model, params, norm, x0, acts, seeds = _case()
  packed = fp8_rollout.pack(params, norm, 3, model.absolute_targets)
  with pytest.raises(ValueError, match="seed words"):
    fp8_rollout.rollout_sampled(packed, x0, acts, seeds.astype(jnp.int32))
  with pytest.raises(ValueError, match="block_rows"):
    fp8_rollout.rollout_sampled(packed, x0, acts, seeds, block_rows=32)
  with pytest.raises(ValueError, match="ring slots"):
    fp8_rollout.rollout_sampled(packed, x0, acts, seeds, slots=3)        # a step has 2 chunks
  with pytest.raises(ValueError, match="swish"):
    fp8_rollout.rollout_sampled(packed, x0, acts, seeds, swish="fast")
  space = fp8_rollout.trace_events(128, 2, 2, layers=1)    # a trace's regions must fit
  assert space != fp8_rollout.trace_events(128, 2, 2, layers=1, stagger=True)
  steps = (space - 4) // fp8_rollout.trace_regions_per_step(128, layers=1) + 1
  long = jnp.zeros((2, steps, 64, 2))
  with pytest.raises(ValueError, match=f"trace at most {steps - 1} steps"):
    fp8_rollout.rollout_sampled(packed, x0, long, seeds, trace_dir="/tmp", interpret=False)
  wide = DynamicsModel(EnsembleConfig(2, (300,), weight_decays=(0, 0)), 3, 2)
  w_state = wide.init(jax.random.key(0))
  with pytest.raises(ValueError, match="at most 256"):
    fp8_rollout.pack(wide.elite_params(w_state), w_state.normalizer, 3, wide.absolute_targets)
  with pytest.raises(ValueError, match="state_columns 64 or 32"):
    fp8_rollout.pack(params, norm, 3, model.absolute_targets, state_columns=16)
  with pytest.raises(ValueError, match="multiple of 128 or 32"):
    fp8_rollout.pack(params, norm, 3, model.absolute_targets, hidden_multiple=64)
  slim = fp8_rollout.pack(params, norm, 3, model.absolute_targets, state_columns=32,
                          hidden_multiple=32)
  assert slim.ring.shape[2] == 64              # 40 units: H' 64 (the heads' 2 x 32 outputs)
  assert fp8_rollout.pack(params, norm, 3, model.absolute_targets,
                          hidden_multiple=32).ring.shape[2] == 128    # the heads' 2 x 64
  with pytest.raises(ValueError, match="swizzles its ring"):   # H' 64 needs the 32-byte one
    fp8_rollout.rollout_sampled(slim, x0, acts, seeds, swizzle=128)
  with pytest.raises(ValueError, match="staggers"):
    fp8_rollout.rollout_sampled(slim, x0, acts, seeds, stagger=True)
  big = DynamicsModel(EnsembleConfig(2, (16,), weight_decays=(0, 0)), 40, 2)
  b_state = big.init(jax.random.key(0))
  with pytest.raises(ValueError, match="at most 32 state dimensions"):
    fp8_rollout.pack(big.elite_params(b_state), b_state.normalizer, 40, big.absolute_targets,
                     state_columns=32)
  assert fp8_rollout.pack(big.elite_params(b_state), b_state.normalizer, 40,
                          big.absolute_targets).first.shape[-1] == 64


def test_planner_plans_on_the_fp8_kernel_as_on_the_bf16_kernel(monkeypatch):
  """PlannerConfig(kernel="wgmma-rollout", compute_dtype="float8_e4m3fn") plans through the
  fp8 kernel (called once a CEM iteration, the prefix stepping on the XLA layers' fp8 emulation
  as it has no fixed steps here; interpreted op by
  op: inside a jit the interpreter's warp groups can stall on this 2-core machine) and, from
  the same key, so the same in-kernel draws (paired, the fp8 default, but 3 states take only
  the cosines of 16 drawn columns, which are the unpaired draws), finds the plan the bf16
  kernel finds for a fresh
  model (whose small outputs leave the noise to decide). Options the fp8 kernel lacks are
  refused by the config and the propagator alike."""
  model = DynamicsModel(EnsembleConfig(2, (16,), weight_decays=(0, 0)), 3, 1)
  state = model.init(jax.random.key(0))
  reward = lambda o, a, nxt: -jnp.sum(nxt ** 2, -1) - 0.1 * jnp.sum(a ** 2, -1)  # noqa: E731
  stop = lambda nxt: jnp.zeros(nxt.shape[:-1])                                   # noqa: E731
  base = dict(horizon=4, population=16, elites=4, iterations=2, propagation="tsinf",
              particles=2, block_rows=64, kernel="wgmma-rollout")
  calls = []
  fp8_call = fp8_rollout.rollout_sampled
  monkeypatch.setattr(fp8_rollout, "rollout_sampled",
                      lambda *a, **kw: calls.append((a[2].shape[1], kw["stagger"],
                                                     kw["pingpong"], kw["carry_state"],
                                                     kw["early_draws"],
                                                     kw.get("candidates", False),
                                                     kw.get("paired_draws"),
                                                     kw.get("live_hidden")))
                      or (jnp.zeros(a[1].shape[:1] + a[2].shape[1:2] + a[1].shape[1:])
                          if stub else fp8_call(*a, **kw)))
  stub = []      # the options' plumbing alone: the kernel's numbers are checked above
  plans = {}
  plain = {"carry_states": False, "draws": "kernel", "candidate_actions": False,
           "paired_draws": False, "live_units": False}       # the defaults off
  for name, dtype, extra in (("bf16", "bfloat16", {}), ("fp8", "float8_e4m3fn", {}),
                             ("staggered", "float8_e4m3fn", {"stagger": True, "turns": False}),
                             ("plain", "float8_e4m3fn", plain)):
    planner = make_model_planner(PlannerConfig(**base, compute_dtype=dtype, **extra), model,
                                 reward, stop, 1)
    stub[:] = [True] if name == "plain" else []
    with jax.disable_jit():
      _, ps, m = planner.act(jax.random.key(1), state, planner.init(), jnp.ones(3),
                             jnp.full((2, 1), 0.5), 2)
    plans[name] = (np.asarray(ps.mean), float(m["plan/predicted_return"]))
  # once a CEM iteration, the horizon's steps; unstaggered by default, turns the kernel's
  # choice (PlannerConfig.turns None) unless set; by default the states carried, the noise
  # drawn early (the kernel's choice: where unstaggered) and the actions one row a
  # candidate, each off where asked (the same numbers either way: the kernel tests above);
  # the draws paired and the swish for the model's 16 units alone, each off where asked
  assert calls == ([(4, False, None, True, None, True, True, 16)] * 2
                   + [(4, True, False, True, None, True, True, 16)] * 2
                   + [(4, False, None, False, False, False, False, None)] * 2)
  fp8, bf16 = plans["fp8"], plans["bf16"]
  np.testing.assert_allclose(fp8[1], bf16[1], rtol=0.02)
  np.testing.assert_allclose(fp8[0], bf16[0], atol=0.05)
  # H' 128: one column block a layer, so unstaggered computes what staggered does
  np.testing.assert_allclose(plans["staggered"][0], fp8[0], atol=1e-6)
  base = {**base, "compute_dtype": "float8_e4m3fn"}
  for bad in (dict(half_chunks=True), dict(draws="xla"), dict(activations="registers"),
              dict(hidden_multiple=16), dict(stagger="across"), dict(swish="tanh-bf16")):
    with pytest.raises(ValueError, match="float8_e4m3fn"):
      PlannerConfig(**base, **bad)
  with pytest.raises(ValueError, match="float8_e4m3fn"):
    PlannerConfig(**{**base, "compute_dtype": "float8_e5m2"})
  assert PlannerConfig(**base, swish="tanh-f16").swish == "tanh-f16"   # the fp8 kernel's only
  with pytest.raises(ValueError, match="tanh-f16"):   # a kernel experiment, not the planner's
    PlannerConfig(**base, swish="poly-f16")
  with pytest.raises(ValueError, match="tanh-f16"):
    PlannerConfig(**{**base, "compute_dtype": "bfloat16"}, swish="tanh-f16")
  with pytest.raises(ValueError, match="float8_e4m3fn"):
    make_model_propagator(model, "tsinf", "float8_e4m3fn", "wgmma-rollout", draws="xla")
  for name in ("carry_states", "candidate_actions", "paired_draws", "live_units"):  # fp8 only
    with pytest.raises(ValueError, match=name):
      PlannerConfig(**{**base, "compute_dtype": "bfloat16"}, **{name: True})
  with pytest.raises(ValueError, match="early"):                  # unstaggered only
    PlannerConfig(**base, draws="kernel-early", stagger=True)
  # 32 state columns where S <= 32 by default (3 here), 64 on request; bf16 refuses the option
  for columns, want in ((None, 32), (64, 64)):
    planner = make_model_planner(PlannerConfig(**base, state_columns=columns), model, reward,
                                 stop, 1)
    assert planner.prepare(state)[2].first.shape[-1] == want
  assert fp8_rollout.default_state_columns(33) == 64
  for bad in (dict(state_columns=48), dict(compute_dtype="bfloat16", state_columns=32)):
    with pytest.raises(ValueError, match="state_columns"):
      PlannerConfig(**{**base, **bad})
  # the narrow layout by default unstaggered: hidden layers padded to a multiple of 32, not
  # 128 (64 asks for 128, as staggering does); the fp8 kernel's alone
  for extra, multiple in (({}, 32), ({"hidden_multiple": 32}, 32), ({"hidden_multiple": 64}, 128),
                          ({"stagger": True}, 128)):
    planner = make_model_planner(PlannerConfig(**base, **extra), model, reward, stop, 1)
    want = fp8_rollout.pack(model.elite_params(state), state.normalizer, 3,
                            model.absolute_targets, 32, multiple).bias.shape[-1]
    assert planner.prepare(state)[2].bias.shape[-1] == want == (64 if multiple == 32 else 128)
  with pytest.raises(ValueError, match="narrow"):
    PlannerConfig(**base, hidden_multiple=32, stagger=True)
  with pytest.raises(ValueError, match="hidden_multiple"):
    PlannerConfig(**{**base, "compute_dtype": "bfloat16"}, hidden_multiple=32)
  with pytest.raises(ValueError, match="narrow"):
    make_model_propagator(model, "tsinf", "bfloat16", "wgmma-rollout", hidden_multiple=32)
