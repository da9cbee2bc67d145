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
  """Reward and termination over W-PETS's augmented states x = (s, pending [n, A]).

  The transition x_t -> x_{t+1} under the chosen action executes x_t's first pending action
  (or the chosen one when n = 0); rewards and terminations are the task's on the s part.
  """
  s, a = task.observation_size, task.action_size

  def reward_fn(x, action, next_x):
    executed = x[..., s:s + a] if delay > 0 else action
    return task.reward_fn(x[..., :s], executed, next_x[..., :s])

  def termination_fn(next_x):
    return task.termination_fn(next_x[..., :s])

  return reward_fn, termination_fn


__all__ = ["ALGOS", "Variant", "VARIANTS", "variant", "augmented_task_fns"]
