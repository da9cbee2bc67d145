"""MuJoCo tasks on MJX through brax's ``PipelineEnv`` (backend ``mjx``).

Rewards, terminations, observations, frame skips and reset noise follow gymnasium's v4 tasks,
with the global x (and, for ant, y) position excluded from the observation. Every task's reward
and termination are pure functions of observations (``reward_fn``/``termination_fn``) so that a
planner can evaluate them on predicted states; ``step`` uses the very same functions. Where
gymnasium needs hidden state, we read it off the observation instead, and say so:

* forward velocity: gymnasium differences the hidden x position over ``dt``; we use the x
  velocity ``qvel[0]`` of the next observation (the MBBL variants do the same);
* walker2d and hopper clip velocities to +-10 in the observation, as gymnasium does, so their
  forward term and hopper's state-range check see the clipped values;
* contacts: brax's models let only a few geoms touch the floor (the ant's torso and legs, and
  the walker's thighs and shins, pass through it); with ``contacts="gymnasium"`` (the default)
  every geom of the robot touches the floor with gymnasium's contact type and margin, as in
  gymnasium's models (and the paper's gym 0.9.4 ones); ``contacts="brax"`` keeps brax's set;
* solver: brax's models stop the constraint solver after 4 Newton iterations (the ant's after
  1), so at contact changes a step depends on the solver's warm start (the last step's
  accelerations), which the observation lacks: the next observation is then not a function of
  the observation and the action. With ``solver="converged"`` (the default) the solver runs to
  MuJoCo's defaults (100 iterations, 50 line-search steps, tolerance 1e-8), as gymnasium's and
  the paper's models do, and ``true_dynamics`` matches ``step``; ``solver="brax"`` keeps brax's
  (the only one before 2026-12-18);
* the physics is brax's: semi-implicit Euler (gymnasium: RK4) with brax's solver settings.

``walker2d-mbbl`` and ``ant-mbbl`` are the variants of the paper's code (facts.md): reward on s_t,
``obs[v] - 3 (obs[0] - h)^2 - 0.1 |a|^2 + 1``, no termination, 1000 steps.

Actions in [-1, 1] are mapped affinely onto each actuator's control range.
"""

from __future__ import annotations

import functools
from xml.etree import ElementTree

import jax
import jax.numpy as jnp
import dats_jax._quiet_imports  # noqa: F401  (before brax: silences mujoco.mjx)
import mujoco
from brax.envs.base import PipelineEnv, State
from brax.io import mjcf
from etils import epath

from dats_jax.envs.base import TaskMixin, clip_action


CONTACTS = ("gymnasium", "brax")
SOLVERS = ("converged", "brax")
# MuJoCo's default solver budget (and gymnasium's); the tolerance (1e-8) is already MuJoCo's.
CONVERGED = {"opt.iterations": 100, "opt.ls_iterations": 50}


def _gymnasium_contacts(worldbody: ElementTree.Element, robot: tuple[int, int, float],
                        brax_only: tuple[str, ...]) -> None:
  """Gives the model's geoms gymnasium's contacts, in its MJCF before MuJoCo compiles it:
  ``robot`` = (contype, conaffinity, margin) for the robot's geoms (those inside a body),
  contype = conaffinity = 1 and the same margin for the world's (the floor); the geoms only
  brax's model has, ``brax_only``, touch nothing.

  Set in the MJCF, not on the compiled model: MuJoCo's C engine also filters by the bodies'
  compiled filters and bounding-volume hierarchies, which only then include every geom that
  can touch (MJX reads the geoms' own filters only, so it is the same either way)."""
  contype, conaffinity, margin = robot
  world = set(map(id, worldbody.findall("geom")))
  for geom in worldbody.iter("geom"):
    if geom.get("name") in brax_only:
      geom.set("contype", "0")
      geom.set("conaffinity", "0")
      continue
    mine = id(geom) in world
    geom.set("contype", str(1 if mine else contype))
    geom.set("conaffinity", str(1 if mine else conaffinity))
    geom.set("margin", repr(float(margin)))


def _check_contacts(mj: mujoco.MjModel, robot: tuple[int, int, float],
                    brax_only: tuple[str, ...]) -> None:
  """The compiled model holds what :func:`_gymnasium_contacts` set (brax fuses bodies
  without joints into their parents, which could move a robot geom into the world)."""
  contype, conaffinity, margin = robot
  for i in range(mj.ngeom):
    if mj.geom(i).name in brax_only:
      want = (0, 0)
    else:
      world = mj.geom_bodyid[i] == 0
      want = (1, 1) if world else (contype, conaffinity)
      if abs(mj.geom_margin[i] - margin) > 1e-12:
        raise AssertionError(f"geom {mj.geom(i).name!r}: margin {mj.geom_margin[i]}")
    got = (int(mj.geom_contype[i]), int(mj.geom_conaffinity[i]))
    if got != want:
      raise AssertionError(f"geom {mj.geom(i).name!r}: contacts {got}, not {want}")


def _load_system(xml_name: str, overrides: dict | None, contacts=None,
                 brax_only: tuple[str, ...] = ()):
  path = epath.resource_path("brax") / "envs/assets" / xml_name
  if contacts is None:
    sys = mjcf.load_model(mjcf.load_mjmodel(path))
  else:
    root = ElementTree.fromstring(path.read_text())
    _gymnasium_contacts(root.find("worldbody"), contacts, brax_only)
    sys = mjcf.loads(ElementTree.tostring(root, encoding="unicode"), asset_path=path.parent)
    _check_contacts(sys.mj_model, contacts, brax_only)
  if overrides:
    sys = sys.tree_replace(overrides)
  return sys


class MJXTask(TaskMixin, PipelineEnv):
  """A gymnasium-style locomotion/manipulation task on MJX.

  Observation: ``qpos[exclude_qpos:]`` then ``qvel`` (clipped to +-qvel_clip if set).
  """

  xml_name: str = ""
  n_frames_default: int = 4
  exclude_qpos: int = 1
  qvel_clip: float | None = None
  pos_noise: float = 5e-3
  vel_noise: float = 5e-3
  vel_noise_normal: bool = False  # gymnasium's ant/halfcheetah draw velocities from a normal
  sys_overrides: dict | None = None
  # gymnasium's (contype, conaffinity, margin) for every geom of the robot, for
  # contacts="gymnasium"; None where brax's model already has gymnasium's contacts
  gym_contacts: tuple[int, int, float] | None = None
  brax_only_geoms: tuple[str, ...] = ()   # geoms gymnasium's model lacks (touch nothing)
  # brax's walker2d/hopper models put the torso at z = 1.25 with rootz = 0; gymnasium's (and
  # the MBBL rewards') observation holds the torso height itself, so we add the offset back.
  height_offset: float = 0.0
  # checked by envs.options before a task is built
  option_choices = {"contacts": CONTACTS, "solver": SOLVERS}

  def __init__(self, n_frames: int | None = None, contacts: str = "gymnasium",
               solver: str = "converged"):
    if contacts not in CONTACTS:
      raise ValueError(f"contacts must be one of {', '.join(CONTACTS)}, got {contacts!r}")
    if solver not in SOLVERS:
      raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
    self.contacts, self.solver = contacts, solver
    overrides = {**(self.sys_overrides or {}), **(CONVERGED if solver == "converged" else {})}
    sys = _load_system(self.xml_name, overrides,
                       self.gym_contacts if contacts == "gymnasium" else None,
                       self.brax_only_geoms)
    super().__init__(sys=sys, backend="mjx", n_frames=n_frames or self.n_frames_default)
    rng = jnp.asarray(sys.mj_model.actuator_ctrlrange, jnp.float32)
    self._ctrl_lo, self._ctrl_hi = rng[:, 0], rng[:, 1]

  @functools.cached_property
  def observation_size(self) -> int:
    """S, from the reset's abstract shape.

    brax's own property runs a reset op by op: about 30 s for walker2d on a 2-core CPU, paid
    on every read.
    """
    return int(jax.eval_shape(self.reset, jax.random.key(0)).obs.shape[-1])

  def to_ctrl(self, action: jax.Array) -> jax.Array:
    """Maps actions in [-1, 1]^A onto the actuators' control ranges."""
    a = clip_action(action)
    return self._ctrl_lo + (a + 1.0) * 0.5 * (self._ctrl_hi - self._ctrl_lo)

  def _obs(self, data) -> jax.Array:
    qvel = data.qd
    if self.qvel_clip is not None:
      qvel = jnp.clip(qvel, -self.qvel_clip, self.qvel_clip)
    qpos = data.q[self.exclude_qpos:]
    if self.height_offset:
      qpos = qpos.at[0].add(self.height_offset)
    return jnp.concatenate([qpos, qvel])

  @property
  def observation_holds_state(self) -> bool:
    """Whether the observation holds the state but for the excluded positions: velocities
    unclipped and the standard observation (reacher's is not)."""
    return self.qvel_clip is None and type(self)._obs is MJXTask._obs

  def true_dynamics(self, obs: jax.Array, action: jax.Array) -> jax.Array:
    """The plant's next observation from an observation: [..., S], [..., A] -> [..., S].

    The observation holds the state but for the excluded positions (global x, and y for the
    ant), on which nothing depends on a flat floor, so the state is rebuilt with them at 0 and
    stepped as ``step`` does. With ``solver="converged"`` it matches ``step`` to float rounding;
    with brax's solver the step also depends on the solver's warm start, which the observation
    lacks, so at contact changes the two differ. Tasks whose observation clips the velocities
    (walker2d, hopper) or does not hold the state (reacher) raise instead.
    """
    if not self.observation_holds_state:
      raise NotImplementedError(f"{type(self).__name__}'s observation does not hold its state")
    nq = self.sys.q_size()
    lead = obs.shape[:-1]
    obs2, act2 = obs.reshape(-1, obs.shape[-1]), action.reshape(-1, action.shape[-1])

    def one(o, a):
      q = jnp.concatenate([jnp.zeros((self.exclude_qpos,), o.dtype), o[:nq - self.exclude_qpos]])
      q = q.at[self.exclude_qpos].add(-self.height_offset)
      data = self.pipeline_init(q, o[nq - self.exclude_qpos:])
      return self._obs(self.pipeline_step(data, self.to_ctrl(a)))

    return jax.vmap(one)(obs2, act2).reshape(*lead, -1)

  def _reset_qpos_qvel(self, rng):
    k1, k2 = jax.random.split(rng)
    q = self.sys.init_q + jax.random.uniform(
        k1, (self.sys.q_size(),), minval=-self.pos_noise, maxval=self.pos_noise)
    if self.vel_noise_normal:
      qd = self.vel_noise * jax.random.normal(k2, (self.sys.qd_size(),))
    else:
      qd = jax.random.uniform(
          k2, (self.sys.qd_size(),), minval=-self.vel_noise, maxval=self.vel_noise)
    return q, qd

  def reset(self, rng: jax.Array) -> State:
    q, qd = self._reset_qpos_qvel(rng)
    data = self.pipeline_init(q, qd)
    zero = jnp.zeros(())
    return State(pipeline_state=data, obs=self._obs(data), reward=zero, done=zero)

  def step(self, state: State, action: jax.Array) -> State:
    data = self.pipeline_step(state.pipeline_state, self.to_ctrl(action))
    obs = self._obs(data)
    reward = self.reward_fn(state.obs, action, obs)
    done = self.termination_fn(obs)
    return state.replace(pipeline_state=data, obs=obs, reward=reward, done=done)


def _sq(action):
  return jnp.sum(jnp.square(clip_action(action)), axis=-1)


def _finite(x):
  return jnp.all(jnp.isfinite(x), axis=-1)


class _Hopping(MJXTask):
  """A gymnasium v4 hopper-family task: forward velocity (``vel_index`` of the observation) + 1
  while healthy - 1e-3 |a|^2, 1000-step episodes."""

  episode_length = 1000
  height_offset = 1.25
  qvel_clip = 10.0
  gym_contacts = (1, 0, 0.0)
  vel_index: int

  def reward_fn(self, obs, action, next_obs):
    return next_obs[..., self.vel_index] + 1.0 - 1e-3 * _sq(action)


class Walker2d(_Hopping):
  """gymnasium Walker2d-v4: forward + 1 (healthy) - 1e-3 |a|^2; ends when unhealthy."""

  xml_name = "walker2d.xml"
  vel_index = 8

  def termination_fn(self, next_obs):
    z, angle = next_obs[..., 0], next_obs[..., 1]
    healthy = (z > 0.8) & (z < 2.0) & (angle > -1.0) & (angle < 1.0)
    return (~healthy).astype(next_obs.dtype)


class Hopper(_Hopping):
  """gymnasium Hopper-v4: forward + 1 - 1e-3 |a|^2; ends when unhealthy."""

  xml_name = "hopper.xml"
  vel_index = 5
  gym_contacts = (1, 1, 1e-3)   # its parts touch each other too

  def termination_fn(self, next_obs):
    z, angle = next_obs[..., 0], next_obs[..., 1]
    rest = next_obs[..., 1:]
    healthy = (jnp.all((rest > -100.0) & (rest < 100.0), axis=-1) & (z > 0.7)
               & (angle > -0.2) & (angle < 0.2))
    return (~healthy).astype(next_obs.dtype)


class HalfCheetah(MJXTask):
  """gymnasium HalfCheetah-v4: forward - 0.1 |a|^2; never terminates."""

  xml_name = "half_cheetah.xml"
  n_frames_default = 5
  gym_contacts = (1, 0, 0.0)
  episode_length = 1000
  pos_noise = 0.1
  vel_noise = 0.1
  vel_noise_normal = True

  def reward_fn(self, obs, action, next_obs):
    return next_obs[..., 8] - 0.1 * _sq(action)


class Ant(MJXTask):
  """gymnasium Ant-v4 (no contact forces): forward + 1 - 0.5 |a|^2; ends when z leaves [0.2, 1]."""

  xml_name = "ant.xml"
  n_frames_default = 5
  gym_contacts = (1, 0, 0.01)
  brax_only_geoms = tuple(f"{leg}_foot_geom" for leg in ("left", "right", "third", "fourth"))
  exclude_qpos = 2
  episode_length = 1000
  pos_noise = 0.1
  vel_noise = 0.1
  vel_noise_normal = True
  # brax's own MJX settings for the ant: a cheap Newton solve, good enough for locomotion.
  sys_overrides = {
      "opt.solver": mujoco.mjtSolver.mjSOL_NEWTON,
      "opt.disableflags": mujoco.mjtDisableBit.mjDSBL_EULERDAMP,
      "opt.iterations": 1,
      "opt.ls_iterations": 4,
  }

  def reward_fn(self, obs, action, next_obs):
    return next_obs[..., 13] + 1.0 - 0.5 * _sq(action)

  def termination_fn(self, next_obs):
    z = next_obs[..., 0]
    healthy = _finite(next_obs) & (z >= 0.2) & (z <= 1.0)
    return (~healthy).astype(next_obs.dtype)


class InvertedPendulum(MJXTask):
  """gymnasium InvertedPendulum-v4: +1 per step; ends when |pole angle| > 0.2."""

  xml_name = "inverted_pendulum.xml"
  n_frames_default = 2
  exclude_qpos = 0
  episode_length = 1000
  pos_noise = 0.01
  vel_noise = 0.01

  def reward_fn(self, obs, action, next_obs):
    return jnp.ones_like(obs[..., 0])

  def termination_fn(self, next_obs):
    ok = _finite(next_obs) & (jnp.abs(next_obs[..., 1]) <= 0.2)
    return (~ok).astype(next_obs.dtype)


class Reacher(MJXTask):
  """gymnasium Reacher-v4: -|fingertip - target| - |a|^2 on s_t, 50 steps.

  Observation: cos q[:2], sin q[:2], target position q[2:], qvel[:2], fingertip - target (3).
  """

  xml_name = "reacher.xml"
  n_frames_default = 2
  episode_length = 50

  def __init__(self, n_frames: int | None = None, contacts: str = "gymnasium",
               solver: str = "converged"):
    super().__init__(n_frames, contacts, solver)
    m = self.sys.mj_model
    self._tip = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "fingertip")
    self._target = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "target")

  def _obs(self, data):
    theta = data.q[:2]
    return jnp.concatenate([jnp.cos(theta), jnp.sin(theta), data.q[2:], data.qd[:2],
                            data.xpos[self._tip] - data.xpos[self._target]])

  def _reset_qpos_qvel(self, rng):
    k1, k2, k3, k4 = jax.random.split(rng, 4)
    q = self.sys.init_q + jax.random.uniform(k1, (self.sys.q_size(),), minval=-0.1, maxval=0.1)
    # gymnasium rejects goals outside the disc of radius 0.2 drawn from the square; a uniform
    # draw on that disc is the same distribution without a loop.
    r = 0.2 * jnp.sqrt(jax.random.uniform(k2))
    phi = jax.random.uniform(k3, minval=-jnp.pi, maxval=jnp.pi)
    q = q.at[2:].set(jnp.array([r * jnp.cos(phi), r * jnp.sin(phi)]))
    qd = jax.random.uniform(k4, (self.sys.qd_size(),), minval=-0.005, maxval=0.005)
    return q, qd.at[2:].set(0.0)

  def reward_fn(self, obs, action, next_obs):
    return -jnp.linalg.norm(obs[..., -3:], axis=-1) - _sq(action)


class Walker2dMBBL(MJXTask):
  """The paper's code's walker: obs qpos[1:] + qvel; reward on s_t; no termination."""

  xml_name = "walker2d.xml"
  episode_length = 1000
  height_offset = 1.25
  gym_contacts = (1, 0, 0.0)

  def reward_fn(self, obs, action, next_obs):
    return obs[..., 8] - 3.0 * (obs[..., 0] - 1.3) ** 2 - 0.1 * _sq(action) + 1.0


class AntMBBL(Ant):
  """The paper's code's ant: obs qpos[2:] + qvel (27); reward on s_t; no termination."""

  def reward_fn(self, obs, action, next_obs):
    return obs[..., 13] - 3.0 * (obs[..., 0] - 0.57) ** 2 - 0.1 * _sq(action) + 1.0

  def termination_fn(self, next_obs):
    return jnp.zeros(next_obs.shape[:-1], next_obs.dtype)
