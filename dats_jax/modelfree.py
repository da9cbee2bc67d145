"""Model-free baselines on the same tasks and delay layer: SAC, augmented-state SAC and RTAC.

* ``sac``: soft actor-critic (Haarnoja et al. 2018; twin Q critics, target critics by Polyak
  averaging, automatic temperature with target entropy -A) on the undelayed task (n = 0).
* ``sac-aug``: the same SAC on the delayed task's augmented state x_t = (s_t, pending actions),
  the field's usual delay baseline. Q(x, a) must learn the buffer shift from data.
* ``rtac``: real-time actor-critic (Ramstedt & Pal 2019), our reading for n >= 1 steps of
  delay. Its critic is a state-value V(x) of the augmented state. The action chosen at t does
  not touch r_t or s_{t+1}; it only enters x_{t+1} as the newest pending action, a part of the
  transition that is known. So with x_{t+1}(a) = x_{t+1} with its newest pending slot replaced
  by a ~ pi(.|x_t):

      V(x_t) <- r_t + gamma (1 - d_t) V_target(x_{t+1}(a)) - alpha log pi(a|x_t)
      policy: maximise E_a~pi [ gamma V(x_{t+1}(a)) - alpha log pi(a|x_t) ] (reparameterised)

  The paper's RTAC shares one network between actor and critic; we keep two networks (the
  reading above is the same either way). As in the RTAC paper, this is exact for n = 1; for
  n > 1 the same update still holds on the augmented state, but x grows with n (Sec. 5).

With observations k steps late (``TrainConfig.obs_delay``), ``sac-aug`` and ``rtac`` take
x_t = (s_{t-k}, the k actions executed since, the n pending): the newest slot is still the
chosen action's, so RTAC's known transition part is unchanged.

Why not brax's SAC trainer: its auto-reset wrapper restores only the physics state and the
observation, not ``state.info``, so a delayed task's pending buffer would leak from one
episode into the next (the very defect of the paper's code that facts.md records); it also runs
one seed per call and cannot resume. The learner below is small and follows the package's
functional style instead.

Training runs a trial as ``B`` parallel episodes (``num_envs``) of T steps in one jitted
``lax.scan`` with ``updates_per_step`` gradient steps per vector step; seeds are vmapped. The
first trial acts uniformly at random, as the model-based variants do. The replay buffer is
:class:`~dats_jax.models.ReplayBuffer`, its ``next_obs`` rows carrying [s', r, done].
"""

from __future__ import annotations

import time
from typing import Any, NamedTuple, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization

from dats_jax import envs
from dats_jax.agents import MODEL_FREE_ALGOS, SACConfig, check_model_free_config
from dats_jax.delay import DelayedEnv
from dats_jax.models import replay_add, replay_sample
from dats_jax.sharding import gather, make_seed_mesh
from dats_jax.trainer import Experiment, RunState, TrainConfig, trial_metrics

class MLP(nn.Module):
  hidden: Sequence[int]
  out: int

  @nn.compact
  def __call__(self, x):
    for h in self.hidden:
      x = nn.relu(nn.Dense(h)(x))
    return nn.Dense(self.out)(x)


class TwinQ(nn.Module):
  hidden: Sequence[int]

  @nn.compact
  def __call__(self, obs, action):
    x = jnp.concatenate([obs, action], -1)
    return MLP(self.hidden, 1, name="q1")(x)[..., 0], MLP(self.hidden, 1, name="q2")(x)[..., 0]


class AgentState(NamedTuple):
  actor: Any
  critic: Any
  target: Any
  log_alpha: jax.Array
  actor_opt: Any
  critic_opt: Any
  alpha_opt: Any


def _pack(next_obs, reward, done):
  return jnp.concatenate([next_obs, reward[..., None], done[..., None]], -1)


def _unpack(packed):
  return packed[..., :-2], packed[..., -2], packed[..., -1]


class SACAgent:
  """Pure init/act/update for ``sac``/``sac-aug`` (twin Q) and ``rtac`` (state value V)."""

  def __init__(self, algo: str, config: SACConfig, obs_size: int, action_size: int,
               delay: int = 0):
    if algo not in MODEL_FREE_ALGOS:
      raise ValueError(f"unknown model-free algorithm {algo!r}")
    self.algo, self.config, self.obs_size, self.action_size = algo, config, obs_size, action_size
    self.delay = delay
    self.actor = MLP(config.hidden_sizes, 2 * action_size)
    self.critic = (MLP(config.hidden_sizes, 1) if algo == "rtac"
                   else TwinQ(config.hidden_sizes))
    self.opt = optax.adam(config.learning_rate)
    self.target_entropy = -float(action_size)

  def init(self, key) -> AgentState:
    ka, kc = jax.random.split(key)
    obs = jnp.zeros((1, self.obs_size))
    actor = self.actor.init(ka, obs)
    critic = (self.critic.init(kc, obs) if self.algo == "rtac"
              else self.critic.init(kc, obs, jnp.zeros((1, self.action_size))))
    log_alpha = jnp.log(jnp.asarray(self.config.init_alpha, jnp.float32))
    return AgentState(actor, critic, critic, log_alpha, self.opt.init(actor),
                      self.opt.init(critic), self.opt.init(log_alpha))

  def sample(self, key, actor_params, obs):
    """Tanh-squashed Gaussian: (action [..., A] in (-1, 1), log-probability [...])."""
    out = self.actor.apply(actor_params, obs)
    mu, log_std = out[..., : self.action_size], jnp.clip(out[..., self.action_size:], -5, 2)
    std = jnp.exp(log_std)
    u = mu + std * jax.random.normal(key, mu.shape)
    a = jnp.tanh(u)
    logp = jnp.sum(-0.5 * jnp.square((u - mu) / std) - log_std - 0.5 * jnp.log(2 * jnp.pi)
                   - jnp.log(1.0 - jnp.square(a) + 1e-6), -1)
    return a, logp

  def _value(self, params, obs):
    return self.critic.apply(params, obs)[..., 0]

  def _with_action(self, next_x, action):
    """x_{t+1} with its newest pending action replaced (RTAC's known transition part)."""
    a = self.action_size
    return next_x.at[..., self.obs_size - a:].set(action)

  def update(self, key, st: AgentState, batch):
    """One gradient step of critic, actor and temperature; returns (state, metrics)."""
    cfg = self.config
    obs, act, packed = batch
    next_obs, rew, done = _unpack(packed)
    alpha = jnp.exp(st.log_alpha)
    k_next, k_pi = jax.random.split(key)

    if self.algo == "rtac":
      a_new, logp_new = self.sample(k_next, st.actor, obs)
      x_next = self._with_action(next_obs, a_new)
      y = rew + cfg.gamma * (1 - done) * self._value(st.target, x_next) - alpha * logp_new
      y = jax.lax.stop_gradient(y)
      critic_loss_fn = lambda p: jnp.mean(jnp.square(self._value(p, obs) - y))
    else:
      na, nlogp = self.sample(k_next, st.actor, next_obs)
      tq1, tq2 = self.critic.apply(st.target, next_obs, na)
      y = jax.lax.stop_gradient(rew + cfg.gamma * (1 - done) * (jnp.minimum(tq1, tq2)
                                                                - alpha * nlogp))
      def critic_loss_fn(p):
        q1, q2 = self.critic.apply(p, obs, act)
        return jnp.mean(jnp.square(q1 - y)) + jnp.mean(jnp.square(q2 - y))
    c_loss, c_grad = jax.value_and_grad(critic_loss_fn)(st.critic)
    c_upd, critic_opt = self.opt.update(c_grad, st.critic_opt, st.critic)
    critic = optax.apply_updates(st.critic, c_upd)

    def actor_loss_fn(p):
      a, logp = self.sample(k_pi, p, obs)
      if self.algo == "rtac":
        value = cfg.gamma * self._value(critic, self._with_action(next_obs, a))
      else:
        q1, q2 = self.critic.apply(critic, obs, a)
        value = jnp.minimum(q1, q2)
      return jnp.mean(alpha * logp - value), logp

    (a_loss, logp), a_grad = jax.value_and_grad(actor_loss_fn, has_aux=True)(st.actor)
    a_upd, actor_opt = self.opt.update(a_grad, st.actor_opt, st.actor)
    actor = optax.apply_updates(st.actor, a_upd)
    ent = jax.lax.stop_gradient(-logp)
    alpha_loss_fn = lambda la: jnp.mean(la * (ent - self.target_entropy))
    al_loss, al_grad = jax.value_and_grad(alpha_loss_fn)(st.log_alpha)
    al_upd, alpha_opt = self.opt.update(al_grad, st.alpha_opt, st.log_alpha)
    log_alpha = optax.apply_updates(st.log_alpha, al_upd)
    target = optax.incremental_update(critic, st.target, cfg.tau)
    new = AgentState(actor, critic, target, log_alpha, actor_opt, critic_opt, alpha_opt)
    return new, {"agent/critic_loss": c_loss, "agent/actor_loss": a_loss,
                 "agent/alpha": jnp.exp(log_alpha), "agent/entropy": jnp.mean(ent)}


def make_trial_fn(agent: SACAgent, env, T: int):
  """One seed's trial: B parallel episodes of T steps with updates inside the scan."""
  cfg = agent.config
  b, a_size = cfg.num_envs, agent.action_size

  def trial(key, st: AgentState, buffer, delay, random_actions: bool):
    key_reset, key_steps = jax.random.split(key)
    s0 = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key_reset, b), delay)

    def body(carry, k):
      s, st, buffer, alive = carry
      k_act, k_upd = jax.random.split(k)
      if random_actions:
        a = jax.random.uniform(k_act, (b, a_size), minval=-1.0, maxval=1.0)
      else:
        a, _ = agent.sample(k_act, st.actor, s.obs)
      nxt = jax.vmap(env.step)(s, a)
      buffer, _ = replay_add(buffer, s.obs, a, _pack(nxt.obs, nxt.reward, nxt.done), alive > 0)

      def do_updates(args):
        st, = args
        def one(st, k):
          batch = replay_sample(k, buffer, cfg.batch_size)
          return agent.update(k, st, batch)
        return jax.lax.scan(one, st, jax.random.split(k_upd, cfg.updates_per_step))

      def skip(args):
        st, = args
        zeros = {"agent/critic_loss": 0.0, "agent/actor_loss": 0.0,
                 "agent/alpha": jnp.exp(st.log_alpha), "agent/entropy": 0.0}
        return st, jax.tree_util.tree_map(
            lambda v: jnp.full((cfg.updates_per_step,), v, jnp.float32), zeros)

      st, m = jax.lax.cond(buffer.size >= cfg.batch_size, do_updates, skip, (st,))
      m = jax.tree_util.tree_map(jnp.mean, m)
      return (nxt, st, buffer, alive * (1 - nxt.done)), (nxt.reward * alive, m)

    carry = (s0, st, buffer, jnp.ones(b))
    (_, st, buffer, _), (rewards, m) = jax.lax.scan(body, carry,
                                                    jax.random.split(key_steps, T))
    return st, buffer, jnp.mean(jnp.sum(rewards, 0)), jax.tree_util.tree_map(jnp.mean, m)

  return trial


def save_actor(path, agent: SACAgent, st: AgentState):
  data = serialization.msgpack_serialize({
      "format": "dats-jax-actor", "algo": agent.algo,
      "actor": jax.tree_util.tree_map(np.asarray, serialization.to_state_dict(st.actor))})
  with open(path, "wb") as f:
    f.write(data)


class ModelFreeExperiment(Experiment):
  """SAC, augmented-state SAC and RTAC behind the same interface as :class:`Experiment`.

  ``state.model`` holds the agent (actor, critic, target, temperature, optimisers); the
  checkpoint, placement and delay machinery are the model-based experiment's. A trial is
  ``num_envs`` parallel episodes with gradient updates inside the scan. Model-free agents
  cannot plan at another delay: ``evaluate`` at a delay other than the trained one refuses.
  """

  def __init__(self, config: TrainConfig, devices: int | str | None = None):
    self.config = config
    self.mesh = make_seed_mesh(devices, config.runs)
    self.task = envs.make(config.env, **config.env_options)
    self.T = config.episode_length or self.task.episode_length
    self.max_delay = config.delay
    observe = "state" if config.algo == "sac" else "augmented"
    self.env = DelayedEnv(self.task, config.delay, max_delay=config.delay,
                          initial_actions=config.initial_actions, observe=observe,
                          obs_delay=config.obs_delay)
    self.agent = SACAgent(config.algo, config.sac, self.env.observation_size,
                          self.task.action_size, config.delay)
    self.capacity = (config.trials + 1) * self.T * config.sac.num_envs
    trial = make_trial_fn(self.agent, self.env, self.T)
    self._trial = jax.jit(jax.vmap(trial, in_axes=(0, 0, 0, 0, None)), static_argnums=4)

  def _init_learner(self, key):
    return self.agent.init(key)

  def _next_obs_size(self) -> int:
    return self.env.observation_size + 2  # [s', r, done]

  def _ahead_thunks(self, state: RunState):
    """The learning trial's program (updates inside the scan), for ``compile_ahead``."""
    _, key_roll = self._trial_keys(state, max(state.trial, 1))
    delays = self._delays(None)
    return {"trial": lambda: self._trial.lower(key_roll, state.model, state.buffer, delays,
                                               False).compile()}

  def run_trial(self, state: RunState, delay=None):
    delays = self._delays(delay)
    trial = state.trial
    _, key_roll = self._trial_keys(state, trial)
    t0 = time.perf_counter()
    if trial > 0:
      self._await_ahead("trial")
    agents, buffers, returns, m = self._trial(key_roll, state.model, state.buffer, delays,
                                              trial == 0)
    returns = gather(returns)
    dt = time.perf_counter() - t0
    metrics: dict[str, Any] = {"trial": trial, "train/trial": trial}
    metrics.update({k: float(np.mean(gather(v))) for k, v in m.items()})
    metrics.update(trial_metrics(trial, returns, buffers, delays,
                                 (trial + 1) * self.T * self.config.sac.num_envs, dt, self.T))
    new = RunState(state.seed_keys, agents, buffers, trial + 1, state.history + (metrics,))
    return new, metrics

  def evaluate(self, state: RunState, delay: int, trial_tag: int = 10**6):
    raise ValueError(f"{self.config.algo} cannot act at another delay without retraining "
                     "(its networks take the augmented state of one delay)")

  def save_models(self, path, state: RunState, seed: int = 0) -> None:
    one = jax.tree_util.tree_map(lambda x: gather(x)[seed], state.model)
    save_actor(path, self.agent, one)


__all__ = ["MODEL_FREE_ALGOS", "SACConfig", "SACAgent", "AgentState", "make_trial_fn",
           "check_model_free_config", "save_actor", "ModelFreeExperiment"]
