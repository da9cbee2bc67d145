"""An MJX task's true dynamics on MuJoCo's C engine: the plant as a planner's model, on CPUs.

``MJXTask.true_dynamics`` steps MJX, which on a CPU costs milliseconds a row (a CEM plan of the
paper's sizes at walker2d's horizon is 75,000 rows a step); MuJoCo's C engine
(``mujoco.rollout``, one thread pool over the rows) steps the same model in float64 50-100
times faster there. :func:`native_dynamics` returns a drop-in replacement for
``task.true_dynamics`` that JAX code (a jitted planner) calls through ``jax.pure_callback``.

The model is the task's: the MuJoCo model MJX was built from, with the options of the MJX
system (the task's overrides, e.g. ``solver="converged"``, live there and not in MuJoCo's), the
same frame skip, control mapping and observation.

Measured (2-core CPU, mujoco 4.2.0, 2026-12-20): on ``walker2d-mbbl`` (converged solver) the
one-step prediction matches MJX's step to 1.4e-4 over 200 random-action steps, falls and lying
included (tests/test_mjx_tasks.py pins it down), and 500 rows take 14-26 ms on 2 threads
(MJX there: about 2.7 ms a row). On ``ant-mbbl`` the engines part: up to 0.15 in the first 5
steps from a reset whose ankles start 0.21 inside the floor, and 6.5 within 60 random steps, so
it is no model of the ant's MJX plant. The model looks the same and the precision is what
differs. From a reset with 3 floor contacts, one physics step of MJX in float32 differs from the
C engine by 0.03 in a velocity, which the ant's stiff contacts then amplify. With
``JAX_ENABLE_X64=1`` (whose reset draws another start, with 1 contact) MJX in float64 matches it
to 1.7e-15.
"""

from __future__ import annotations

import copy
import dataclasses
import enum
import os

import jax
import numpy as np


def native_model(task):
  """A copy of ``task``'s MuJoCo model with the MJX system's options (``sys.opt``: solver
  budget, flags, timestep, ...), which the task's overrides set there and not in MuJoCo's."""
  model = copy.deepcopy(task.sys.mj_model)
  for field in dataclasses.fields(task.sys.opt):
    if field.name.startswith("_") or not hasattr(model.opt, field.name):
      continue
    value = getattr(task.sys.opt, field.name)
    value = np.asarray(int(value) if isinstance(value, enum.Enum) else value)
    current = getattr(model.opt, field.name)
    if isinstance(current, np.ndarray):
      current[...] = value
    else:
      setattr(model.opt, field.name, type(current)(value.item()))
  return model


def native_dynamics(task, threads: int | None = None):
  """``dynamics(obs [..., S], action [..., A]) -> [..., S]``: ``task.true_dynamics`` stepped
  by MuJoCo's C engine on ``threads`` CPU threads (default: every core).

  The state is rebuilt from the observation as ``true_dynamics`` does (the excluded positions
  at 0), held for the task's frame skip under the action's controls, and observed again.
  Callable from jitted code (one host call per application, every leading dimension and any
  vmap folded into one batch of rows). Tasks whose observation does not hold the state raise
  NotImplementedError, as ``true_dynamics`` does.
  """
  import mujoco
  from mujoco import rollout

  from dats_jax.envs.mjx_tasks import MJXTask
  if not isinstance(task, MJXTask):
    raise TypeError(f"native dynamics need an MJX task, got {type(task).__name__}")
  if not task.observation_holds_state:
    raise NotImplementedError(f"{type(task).__name__}'s observation does not hold its state")
  model = native_model(task)
  threads = threads or os.cpu_count() or 1
  datas = [mujoco.MjData(model) for _ in range(threads)]
  nq, nv, ex = model.nq, model.nv, task.exclude_qpos
  frames = int(task._n_frames)
  lo, hi = np.asarray(task._ctrl_lo, np.float64), np.asarray(task._ctrl_hi, np.float64)
  spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
  nstate = mujoco.mj_stateSize(model, spec)
  template = np.zeros(nstate)
  mujoco.mj_getState(model, datas[0], template, spec)  # time, act, mocap... at their defaults
  q_at = 1                                           # FULLPHYSICS: [time, qpos, qvel, ...]

  def host(obs, action):
    lead = obs.shape[:-1]
    o = np.asarray(obs, np.float64).reshape(-1, obs.shape[-1])
    a = np.broadcast_to(np.asarray(action, np.float64),
                        lead + action.shape[-1:]).reshape(-1, action.shape[-1])
    state = np.tile(template, (o.shape[0], 1))
    state[:, q_at + ex:q_at + nq] = o[:, :nq - ex]
    state[:, q_at + ex] -= task.height_offset
    state[:, q_at + nq:q_at + nq + nv] = o[:, nq - ex:]
    ctrl = lo + (np.clip(a, -1.0, 1.0) + 1.0) * 0.5 * (hi - lo)
    control = np.repeat(ctrl[:, None, :], frames, axis=1)
    out, _ = rollout.rollout(model, datas, state, control, persistent_pool=True)
    last = out[:, -1]
    nxt = np.concatenate([last[:, q_at + ex:q_at + nq], last[:, q_at + nq:q_at + nq + nv]], -1)
    nxt[:, 0] += task.height_offset
    return nxt.astype(obs.dtype).reshape(lead + (obs.shape[-1],))

  def dynamics(obs, action):
    out = jax.ShapeDtypeStruct(obs.shape, obs.dtype)
    return jax.pure_callback(host, out, obs, action, vmap_method="broadcast_all")

  dynamics.model = model
  return dynamics
