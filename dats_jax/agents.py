"""The four model-based variants of the paper (Sec. 5.1) and what each learns and plans with.

=============  ==========  ==============  ==================  ==============================
variant        task delay  model learns    replay records      planner
=============  ==========  ==============  ==================  ==============================
``pets``       none (n=0)  p(s'|s, a)      executed action     plain PETS
``pets-blind`` n           p(s'|s, a)      the *chosen* action plans from s_t as if n = 0
``wpets``      n           x' = f(x, a)    (x_t, chosen, x_t+1) plans over the augmented state
``dats``       n           p(s'|s, a)      executed action     rolls through pending, then plans
=============  ==========  ==============  ==================  ==============================

W-PETS learns the whole augmented dynamics of the DA-MDP, the known buffer shift included;
DATS learns only the plant and applies the shift exactly, which is why its model transfers
between delays. The delay-blind agent pairs s_t with the action it chose at t, which is not the
action that moved the plant: it learns the wrong dynamics (the paper's "PETS n=1").

The model-free baselines (``sac``, ``sac-aug``, ``rtac``; :mod:`dats_jax.modelfree`) are named
here too, with their configuration, so that the trainer can validate any algorithm.
"""

from __future__ import annotations

import dataclasses

ALGOS = ("dats", "pets", "pets-blind", "wpets")


@dataclasses.dataclass(frozen=True)
class Variant:
  name: str
  observe: str            # DelayedEnv observation: "state" or "augmented"
  record_executed: bool   # replay pairs s_t with the executed (True) or chosen (False) action
  delay_aware: bool       # the planner rolls particles through the pending actions


VARIANTS = {
    "dats": Variant("dats", "state", True, True),
    "pets": Variant("pets", "state", True, True),
    "pets-blind": Variant("pets-blind", "state", False, False),
    "wpets": Variant("wpets", "augmented", False, False),
}


def variant(name: str) -> Variant:
  if name not in VARIANTS:
    raise ValueError(f"unknown algorithm {name!r}; valid: {', '.join(ALGOS)}")
  return VARIANTS[name]


def augmented_task_fns(task, delay: int):
  """Reward and termination over W-PETS's augmented states x = (s, actions [delay, A]).

  The transition x_t -> x_{t+1} under the chosen action executes x_t's first action slot (or
  the chosen one when the delay is 0); rewards and terminations are the task's on the s part.
  With observations k steps late, x = (s_{t-k}, the k actions executed since, the n pending)
  and ``delay`` is k + n: the first slot is the action that ran at the seen state s_{t-k}, so
  the scored rewards are the plant's, k steps behind.
  """
  s, a = task.observation_size, task.action_size

  def reward_fn(x, action, next_x):
    executed = x[..., s:s + a] if delay > 0 else action
    return task.reward_fn(x[..., :s], executed, next_x[..., :s])

  def termination_fn(next_x):
    return task.termination_fn(next_x[..., :s])

  return reward_fn, termination_fn


MODEL_FREE_ALGOS = ("sac", "sac-aug", "rtac")


@dataclasses.dataclass(frozen=True)
class SACConfig:
  """Sizes and numbers of the model-free learners (SAC defaults of Haarnoja et al.)."""

  hidden_sizes: tuple[int, ...] = (256, 256)
  learning_rate: float = 3e-4
  batch_size: int = 256
  gamma: float = 0.99
  tau: float = 0.005
  init_alpha: float = 1.0
  num_envs: int = 1
  updates_per_step: int = 1

  def __post_init__(self):
    object.__setattr__(self, "hidden_sizes", tuple(int(h) for h in self.hidden_sizes))
    if self.batch_size < 1 or self.num_envs < 1 or self.updates_per_step < 1:
      raise ValueError("batch_size, num_envs and updates_per_step must be >= 1")
    if not 0.0 < self.gamma <= 1.0 or not 0.0 < self.tau <= 1.0:
      raise ValueError("gamma and tau must be in (0, 1]")
    if any(h < 1 for h in self.hidden_sizes):
      raise ValueError(f"hidden_sizes must be positive widths, got {self.hidden_sizes}")
    for name in ("learning_rate", "init_alpha"):
      value = getattr(self, name)
      if not 0.0 < value < float("inf"):
        raise ValueError(f"{name} must be positive and finite, got {value}")


def check_model_free_config(algo: str, delay: int):
  if algo == "sac" and delay != 0:
    raise ValueError("sac runs on the undelayed task: use --delay 0 (or sac-aug / rtac)")
  if algo == "rtac" and delay < 1:
    raise ValueError("rtac needs a delay of at least 1 (its critic values augmented states)")


__all__ = ["ALGOS", "MODEL_FREE_ALGOS", "Variant", "VARIANTS", "variant", "augmented_task_fns",
           "SACConfig", "check_model_free_config"]
