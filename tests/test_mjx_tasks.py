"""Each MJX task resets and steps under jit; reward/termination functions agree with step.

Each task is one compiled function (a reset and a 3-step scan; 300 steps for the ant, to tip it
over), the slowest part of the suite.
"""

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from dats_jax import envs

pytestmark = pytest.mark.mjx

EXPECTED = {  # name: (observation size, action size)
    "walker2d": (17, 6), "ant": (27, 8), "halfcheetah": (17, 6), "hopper": (11, 3),
    "inverted_pendulum": (4, 1), "reacher": (11, 2), "walker2d-mbbl": (17, 6),
    "ant-mbbl": (27, 8),
}


@pytest.mark.parametrize("name", list(EXPECTED))
def test_mjx_task_resets_and_steps(name, compile_count):
  task = envs.make(name)
  jax.random.key(0)  # its own tiny compile, the first time only
  before = compile_count()
  assert (task.observation_size, task.action_size) == EXPECTED[name]
  assert compile_count() == before  # the sizes come from shapes, not from running a reset

  @jax.jit
  def run(key, actions):
    s0 = task.reset(key)
    def body(s, a):
      n = task.step(s, a)
      return n, (s.obs, n.obs, n.reward, n.done)
    return jax.lax.scan(body, s0, actions)[1]

  # The ant runs long enough to tip over: with brax's contact set its torso then sinks through
  # the floor (to z = -0.4 within 300 random steps); gymnasium's keeps it above.
  steps = 300 if name.startswith("ant") else 3
  actions = jax.random.uniform(jax.random.key(1), (steps, task.action_size), minval=-1, maxval=1)
  obs, nxt, rew, done = run(jax.random.key(0), actions)
  assert obs.shape == (steps, EXPECTED[name][0])
  assert np.all(np.isfinite(nxt)) and np.all(np.isfinite(rew))
  assert not np.any(done[:3])  # a fresh task is healthy for its first steps
  if name.startswith("ant"):
    assert float(nxt[:, 0].min()) > 0.2  # the torso (a sphere of radius 0.25) stays on the floor
  np.testing.assert_allclose(task.reward_fn(obs, actions, nxt), rew, rtol=1e-5, atol=1e-5)
  np.testing.assert_array_equal(task.termination_fn(nxt), done)
  if name in ("walker2d", "hopper", "walker2d-mbbl"):
    assert 1.1 < float(obs[0, 0]) < 1.4  # the torso height, as in gymnasium


@pytest.mark.parametrize("name,solver", [("walker2d-mbbl", "converged"),
                                         ("ant-mbbl", "converged"), ("ant-mbbl", "brax")])
def test_the_next_observation_follows_from_the_observation_with_the_converged_solver(name, solver):
  """With the converged solver, ``true_dynamics`` (the state rebuilt from the observation)
  predicts ``step``'s next observation through falls and landings; with brax's 1-iteration
  ant solver it cannot, since the step then depends on the solver's warm start. For the
  walker the same model on MuJoCo's C engine (``native_dynamics``, float64) predicts it too,
  falls included (three of the four walkers below half their start height for 15-21 of the 60
  steps); for
  the ant the two engines part (see dats_jax/envs/native.py)."""
  from dats_jax.envs.native import native_dynamics
  task = envs.make(name, solver=solver)
  assert int(task.sys.opt.iterations) == (100 if solver == "converged" else 1)
  native = native_dynamics(task, threads=2)
  assert native.model.opt.iterations == int(task.sys.opt.iterations)

  @jax.jit
  def errors(keys, actions):  # [B] keys, [T, B, A] -> 3 x [T, B]
    def body(s, a):
      n = jax.vmap(task.step)(s, a)
      return n, (jnp.abs(n.obs - task.true_dynamics(s.obs, a)).max(-1),
                 jnp.abs(n.obs - native(s.obs, a)).max(-1), s.obs[..., 0])
    return jax.lax.scan(body, jax.vmap(task.reset)(keys), actions)[1]

  actions = jax.random.uniform(jax.random.key(1), (60, 4, task.action_size), minval=-1, maxval=1)
  err, native_err, height = map(np.asarray, errors(jax.random.split(jax.random.key(0), 4),
                                                   actions))
  if solver == "converged":   # measured: at most 9e-4 over 300 steps of 8 copies, either task
    assert err.max() < 1e-2, err.max()
  else:                       # measured: 0.13 by the third step, up to 17 in 300 steps
    assert err.max() > 0.05, err.max()
  if name == "walker2d-mbbl":  # measured: at most 1.3e-4 (1.4e-4 over 200 steps of one copy)
    assert (height < 0.5 * height[0]).sum(0).max() > 10   # a fall among the steps
    assert native_err.max() < 1e-2, native_err.max()
  with pytest.raises(ValueError, match="solver must be one of converged, brax"):
    envs.make(name, solver="exact")


def test_native_dynamics_needs_an_mjx_task_whose_observation_holds_the_state():
  from dats_jax.envs.native import native_dynamics
  with pytest.raises(NotImplementedError, match="does not hold its state"):
    native_dynamics(envs.make("walker2d"))      # velocities clipped in the observation
  with pytest.raises(TypeError, match="MJX task"):
    native_dynamics(envs.make("pendulum"))


GYM_ASSETS = {"walker2d": "walker2d", "walker2d-mbbl": "walker2d", "hopper": "hopper",
              "halfcheetah": "half_cheetah", "ant": "ant", "ant-mbbl": "ant"}


@pytest.mark.parametrize("name", list(GYM_ASSETS))
def test_floor_contacts_are_gymnasiums(name):
  """Every geom gymnasium's model has gets its contype, conaffinity and margin (the robot's
  parts all touch the floor); geoms only brax's model has touch nothing; contacts="brax" keeps
  brax's filters, under which some of the robot passes through the floor."""
  gymnasium = pytest.importorskip("gymnasium")
  import mujoco
  ref = mujoco.MjModel.from_xml_path(
      str(Path(gymnasium.__file__).parent / "envs/mujoco/assets" / f"{GYM_ASSETS[name]}.xml"))
  ours = envs.make(name).sys.mj_model
  ref_names = [ref.geom(i).name for i in range(ref.ngeom)]
  for i in range(ours.ngeom):
    geom = ours.geom(i).name
    got = (int(ours.geom_contype[i]), int(ours.geom_conaffinity[i]), float(ours.geom_margin[i]))
    if geom in ref_names:
      j = ref_names.index(geom)
      want = (int(ref.geom_contype[j]), int(ref.geom_conaffinity[j]), float(ref.geom_margin[j]))
      assert got == pytest.approx(want), geom
    else:
      assert got[:2] == (0, 0), geom
  brax = envs.make(name, contacts="brax").sys.mj_model
  assert int(brax.geom_contype.sum()) < int(ours.geom_contype.sum())
  with pytest.raises(ValueError, match="contacts"):
    envs.make(name, contacts="none")


@pytest.mark.parametrize("name,pose", [("walker2d-mbbl", {1: -1.23, 2: 1.5708}),  # lying
                                       ("ant-mbbl", {2: 0.03})])                   # squashed
def test_the_c_engine_finds_every_floor_contact_the_geom_filters_allow(name, pose):
  """In a pose where much of the robot is inside the floor, MuJoCo's C engine (which
  native_dynamics steps) reports a contact for every geom pair the geoms' filters allow and
  ``mj_geomDistance`` finds penetrating: its broad phase filters by compiled body filters and
  bounding volumes, which miss geoms whose filters were changed after compiling."""
  import mujoco

  from dats_jax.envs.native import native_model
  model = native_model(envs.make(name))
  data = mujoco.MjData(model)
  data.qpos[:] = model.qpos0
  for i, v in pose.items():
    data.qpos[i] = v
  mujoco.mj_forward(model, data)
  allowed = lambda a, b: bool(model.geom_contype[a] & model.geom_conaffinity[b]
                              or model.geom_contype[b] & model.geom_conaffinity[a])
  want = {(a, b) for a in range(model.ngeom) for b in range(a + 1, model.ngeom)
          if model.geom_bodyid[a] != model.geom_bodyid[b] and allowed(a, b)
          and mujoco.mj_geomDistance(model, data, a, b, 1.0, None) < 0}
  got = {tuple(sorted(g)) for g in data.contact.geom[:data.ncon]}
  assert len(want) >= 3, want
  assert want <= got, sorted(model.geom(a).name + "/" + model.geom(b).name for a, b in want - got)
