"""The delay-aware MDP (DA-MDP, Definition 2 of the paper) as a brax ``Env`` wrapper.

With an action delay n, the action chosen at step t executes at t + n. The n actions chosen but
not yet executed, a_t .. a_{t+n-1}, sit in a *pending buffer* of fixed shape [D_max, A] that lives
in ``state.info`` (and so in any scan carry). Slot 0 holds the action executed at the next step;
slots >= n are unused and kept at zero. The delay n itself is a traced int32 in
``state.info["delay"]``: any n in [0, D_max] runs through the same compiled code.

The buffer functions below are pure and shared with the planner (the DATS prefix) and the
W-PETS model (its known buffer shift), so the environment and the models agree by construction.
Per-step random delays can be added by writing a different n into ``info["delay"]`` each step;
a decreasing delay would then need a policy for actions that become due together (not built yet).
"""

from __future__ import annotations

import numbers

import jax
import jax.numpy as jnp
import numpy as np
import dats_jax._quiet_imports  # noqa: F401  (before brax: silences mujoco.mjx)
from brax.envs.base import Env, State, Wrapper

OBSERVE_MODES = ("state", "augmented")


def init_buffer(initial_actions: jax.Array, delay: jax.Array) -> jax.Array:
  """The buffer at reset: c_0..c_{n-1} in slots 0..n-1, zeros after.

  Args:
    initial_actions: [D_max, A] initial action sequence (rows >= n are ignored).
    delay: int scalar n in [0, D_max].

  Returns:
    [D_max, A] pending buffer.
  """
  valid = jnp.arange(initial_actions.shape[0]) < delay
  return jnp.where(valid[:, None], initial_actions, 0.0)


def push(buffer: jax.Array, delay: jax.Array, action: jax.Array):
  """Commits ``action`` (executes at t + n) and pops the action due now.

  Args:
    buffer: [D_max, A] pending buffer with n valid slots.
    delay: int scalar n in [0, D_max].
    action: [A] the action chosen at t.

  Returns:
    (executed [A], new buffer [D_max, A]). With n = 0 the chosen action executes at once.
  """
  if buffer.shape[0] == 0:
    return action, buffer
  executed = jnp.where(delay > 0, buffer[0], action)
  shifted = jnp.concatenate([buffer[1:], jnp.zeros_like(buffer[:1])], axis=0)
  slot = jnp.arange(buffer.shape[0]) == delay - 1
  return executed, jnp.where(slot[:, None], action, shifted)


def _check_int(name: str, value, low: int = 0) -> int:
  if isinstance(value, bool) or not isinstance(value, numbers.Integral):
    raise ValueError(f"{name} must be an integer, got {value!r}")
  if value < low:
    raise ValueError(f"{name} must be >= {low}, got {value}")
  return int(value)


class DelayedEnv(Wrapper):
  """An env whose actions execute ``delay`` steps late (and, optionally, whose observations lag).

  Args:
    env: a task (brax ``Env`` with actions in [-1, 1]).
    delay: default action delay n used by ``reset``; ``reset(key, delay=k)`` overrides it
      without recompiling, for any k in [0, max_delay].
    max_delay: static bound D_max on the delay (default: ``delay``); fixes the buffer shape.
    initial_actions: c_0..c_{n-1}, shape [delay, A] or [max_delay, A], inside [-1, 1]; default
      zeros. Restored at every reset.
    observe: ``"state"`` gives the (possibly delayed) task observation s; ``"augmented"`` gives
      x_t = (s, executed history, pending buffer) flattened, for W-PETS and model-free baselines
      (size S + (obs_delay + D_max) A; unused slots are zero).
    obs_delay: observations lag k steps: at step t the agent sees s_{t-k} (s_0 while t < k).
      From the agent's side this is one more delay of k steps (Katsikopoulos & Engelbrecht):
      ``plan_inputs`` returns the k executed actions since that observation followed by the
      pending buffer, with effective delay k + n. Static.

  ``state.info`` holds ``delay`` (n), ``pending`` [D_max, A], ``executed_action`` [A] (the action
  that ran this step), ``true_obs`` (the undelayed task observation s_t), and with obs_delay > 0
  ``obs_history`` [k+1, S] and ``action_history`` [k, A].
  """

  def __init__(self, env: Env, delay: int, max_delay: int | None = None,
               initial_actions=None, observe: str = "state", obs_delay: int = 0):
    super().__init__(env)
    delay = _check_int("delay", delay)
    max_delay = delay if max_delay is None else _check_int("max_delay", max_delay)
    if delay > max_delay:
      raise ValueError(f"delay ({delay}) must not exceed max_delay ({max_delay})")
    if observe not in OBSERVE_MODES:
      raise ValueError(f"observe must be one of {OBSERVE_MODES}, got {observe!r}")
    self.delay = delay
    self.max_delay = max_delay
    self.observe = observe
    self.obs_delay = _check_int("obs_delay", obs_delay)
    self.initial_actions = self._check_initial_actions(initial_actions)

  def _check_initial_actions(self, initial_actions) -> jax.Array:
    a = self.env.action_size
    if initial_actions is None:
      return jnp.zeros((self.max_delay, a), jnp.float32)
    arr = np.asarray(initial_actions, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != a or arr.shape[0] not in (self.delay, self.max_delay):
      raise ValueError(
          f"initial_actions must have shape ({self.delay}, {a}) or ({self.max_delay}, {a}) "
          f"(delay or max_delay rows of action_size), got {arr.shape}")
    if not np.all(np.isfinite(arr)) or np.any(np.abs(arr) > 1.0):
      raise ValueError("initial_actions must be finite and inside the action bounds [-1, 1]")
    padded = np.zeros((self.max_delay, a))
    padded[: arr.shape[0]] = arr
    return jnp.asarray(padded, jnp.float32)

  @property
  def observation_size(self) -> int:
    s = self.env.observation_size
    if self.observe == "augmented":
      return s + (self.obs_delay + self.max_delay) * self.env.action_size
    return s

  def _seen(self, info) -> jax.Array:
    """[S] the task observation the agent has now: s_{t-k} (s_t without an observation delay)."""
    return info["obs_history"][0] if self.obs_delay else info["true_obs"]

  def _observe(self, info) -> jax.Array:
    seen = self._seen(info)
    if self.observe == "state":
      return seen
    return jnp.concatenate([seen, self.pending_actions(info).reshape(-1)])

  def pending_actions(self, info) -> jax.Array:
    """[k + D_max, A]: executed actions since the seen observation, then the pending buffer."""
    if not self.obs_delay:
      return info["pending"]
    return jnp.concatenate([info["action_history"], info["pending"]], axis=0)

  def plan_inputs(self, state: State):
    """(observation seen [S], pending actions [k + D_max, A], effective delay k + n)."""
    return (self._seen(state.info), self.pending_actions(state.info),
            state.info["delay"] + self.obs_delay)

  def reset(self, rng: jax.Array, delay=None) -> State:
    if delay is None:
      delay = self.delay
    elif isinstance(delay, numbers.Integral) or isinstance(delay, bool):
      delay = _check_int("delay", delay)
      if delay > self.max_delay:
        raise ValueError(f"delay ({delay}) must not exceed max_delay ({self.max_delay})")
    n = jnp.asarray(delay, jnp.int32)
    inner = self.env.reset(rng)
    info = dict(inner.info)
    info.update(delay=n, pending=init_buffer(self.initial_actions, n),
                executed_action=jnp.zeros(self.env.action_size, jnp.float32),
                true_obs=inner.obs)
    if self.obs_delay:
      info["obs_history"] = jnp.repeat(inner.obs[None], self.obs_delay + 1, axis=0)
      info["action_history"] = jnp.zeros((self.obs_delay, self.env.action_size), jnp.float32)
    return inner.replace(obs=self._observe(info), info=info)

  def step(self, state: State, action: jax.Array) -> State:
    info = state.info
    executed, pending = push(info["pending"], info["delay"], action)
    # The task sees its own observation, never the delayed or augmented one.
    nxt = self.env.step(state.replace(obs=info["true_obs"]), executed)
    info = dict(nxt.info)
    info.update(pending=pending, executed_action=executed, true_obs=nxt.obs)
    if self.obs_delay:
      info["obs_history"] = jnp.concatenate([info["obs_history"][1:], nxt.obs[None]], axis=0)
      info["action_history"] = jnp.concatenate([info["action_history"][1:], executed[None]],
                                               axis=0)
    return nxt.replace(obs=self._observe(info), info=info)
