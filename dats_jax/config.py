"""What defines a run: :class:`TrainConfig` (validated, JSON round-trip) and the helpers that
read a delay sweep's runs (``TrainConfig(delays=...)``; :func:`metrics_at_delay`).

No JAX computation here: a config is built and checked before anything compiles.
"""

from __future__ import annotations

import dataclasses
import numbers

import numpy as np

from dats_jax import envs
from dats_jax.agents import MODEL_FREE_ALGOS, SACConfig, check_model_free_config, variant
from dats_jax.models import EnsembleConfig
from dats_jax.planning import PlannerConfig, canonical_propagation

# Observation delays (TrainConfig.obs_delay): the agents of the delayed task (the augmented
# state x_t = (s_{t-k}, the k executed actions since, the n pending) for wpets, sac-aug, rtac).
OBS_DELAY_ALGOS = ("dats", "pets-blind", "wpets", "sac-aug", "rtac")
# Delay sweeps (TrainConfig.delays): the agents whose state does not depend on the delay.
SWEEP_ALGOS = ("dats", "pets-blind")


@dataclasses.dataclass(frozen=True)
class TrainConfig:
  """Everything that defines a run (JSON round-trips through :meth:`to_dict`)."""

  algo: str = "dats"
  env: str = "pendulum"
  env_options: dict | None = None     # the task's options (envs.options; None: its defaults)
  delay: int = 1
  max_delay: int | None = None        # D_max (default: the largest delay)
  obs_delay: int = 0                  # k: observations arrive k steps late (beyond the paper)
  delays: tuple | None = None         # a sweep: ``seeds`` runs at each of these delays at once
  trials: int = 10                    # planning trials after the one random trial
  episode_length: int | None = None   # T (default: the task's)
  seeds: int = 1
  seed: int = 0
  initial_actions: tuple | None = None  # [delay, A] nested tuples; default zeros
  ensemble: EnsembleConfig = EnsembleConfig()
  planner: PlannerConfig = PlannerConfig()
  sac: SACConfig = SACConfig()        # the model-free baselines' settings

  def __post_init__(self):
    if self.env_options is not None and not isinstance(self.env_options, dict):
      raise ValueError(f"env_options must be a dict of task options, got {self.env_options!r}")
    # every option recorded, defaults included, so that config.json says what the task was
    object.__setattr__(self, "env_options", envs.options(self.env, self.env_options))
    model_free = self.algo in MODEL_FREE_ALGOS
    if not model_free:
      variant(self.algo)  # validates the name
    for name in ("delay", "obs_delay", "trials", "seeds", "seed"):
      value = getattr(self, name)
      if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise ValueError(f"{name} must be a non-negative integer, got {value!r}")
    if self.seeds < 1:
      raise ValueError("seeds must be >= 1")
    if self.algo == "pets" and self.delay != 0:
      raise ValueError("pets runs on the undelayed task: use --delay 0 (or pets-blind / dats)")
    if self.obs_delay and self.algo not in OBS_DELAY_ALGOS:
      hint = "dats" if self.algo == "pets" else "sac-aug or rtac"
      raise ValueError(f"obs_delay is supported by {', '.join(OBS_DELAY_ALGOS)}, not by "
                       f"{self.algo}, the undelayed reference: use {hint}")
    if self.delays is not None:
      self._check_delays()
    top = self.delay if self.delays is None else max(self.delays)
    if self.max_delay is not None and self.max_delay < top:
      what = "delay" if self.delays is None else "the largest of delays"
      raise ValueError(f"max_delay ({self.max_delay}) must be >= {what} ({top})")
    if self.episode_length is not None and self.episode_length < 1:
      raise ValueError("episode_length must be >= 1")
    if model_free:
      check_model_free_config(self.algo, self.delay)
    if self.algo in ("wpets", "sac-aug", "rtac") and self.max_delay not in (None, self.delay):
      raise ValueError(f"{self.algo} learns on a state of fixed delay: max_delay must equal "
                       "delay")
    if isinstance(self.sac, dict):
      object.__setattr__(self, "sac", SACConfig(**self.sac))
    if isinstance(self.ensemble, dict):
      object.__setattr__(self, "ensemble", EnsembleConfig(**self.ensemble))
    if isinstance(self.planner, dict):
      object.__setattr__(self, "planner", PlannerConfig(**self.planner))
    if self.initial_actions is not None:
      object.__setattr__(self, "initial_actions",
                         tuple(tuple(float(v) for v in row) for row in self.initial_actions))
    if not model_free:
      check_particles_split(self.planner, self.ensemble)
    if not model_free and variant(self.algo).delay_aware:
      check_horizon_covers(self.planner, top + self.obs_delay)

  def _check_delays(self):
    d = self.delays
    if isinstance(d, (str, bytes)) or not hasattr(d, "__iter__"):
      raise ValueError(f"delays must be a sequence of non-negative integers, got {d!r}")
    d = tuple(d)
    if not d or any(isinstance(v, bool) or not isinstance(v, numbers.Integral) or v < 0
                    for v in d):
      raise ValueError(f"delays must be a non-empty sequence of non-negative integers, got {d!r}")
    d = tuple(int(v) for v in d)
    if len(set(d)) != len(d):
      raise ValueError(f"delays must be distinct, got {list(d)}")
    if self.algo not in SWEEP_ALGOS:
      raise ValueError(f"a delay sweep is supported by {' and '.join(SWEEP_ALGOS)}, not by "
                       f"{self.algo} (its model or state is tied to one delay)")
    if self.delay not in d:
      raise ValueError(f"delay ({self.delay}) must be one of delays {list(d)} (reset's default)")
    object.__setattr__(self, "delays", d)

  @property
  def runs(self) -> int:
    """How many runs are vmapped: ``seeds``, times ``len(delays)`` for a sweep."""
    return self.seeds * (1 if self.delays is None else len(self.delays))

  @property
  def run_delays(self) -> tuple:
    """[runs] the delay of each run: ``seeds`` runs per entry of ``delays``, in order."""
    return tuple(np.repeat(self.delays or (self.delay,), self.seeds).tolist())

  def to_dict(self) -> dict:
    return dataclasses.asdict(self)

  @classmethod
  def from_dict(cls, d: dict, strict: bool = True) -> "TrainConfig":
    """The config of :meth:`to_dict`. A dict from before task options were recorded (no
    ``env_options``) is refused for the MJX tasks, whose contacts changed then, unless
    ``strict`` is False (reading old results: the task's current defaults are filled in). An
    MJX task's options without a ``solver`` are from before the option existed, when every
    run used brax's solver: ``solver="brax"`` is filled in."""
    if strict and "env_options" not in d and d.get("env") in envs.MJX_TASKS:
      raise ValueError(
          "this config predates recorded task options (env_options): runs started before "
          "commit 7f455d7 (2026-12-17) used brax's floor contacts, later ones gymnasium's; add "
          '"env_options": {"contacts": "brax"} (or "gymnasium") to it to go on')
    d = with_implicit_options(dict(d))
    d["ensemble"] = EnsembleConfig(**d.get("ensemble", {}))
    d["planner"] = PlannerConfig(**d.get("planner", {}))
    d["sac"] = SACConfig(**d.get("sac", {}))
    return cls(**d)


def with_implicit_options(d: dict) -> dict:
  """A config dict with the options that older configs left implicit written out: an MJX
  task's config without a ``solver`` option predates it, and every such run used brax's; a
  planner without ``swish`` or ``mma`` predates them, and ran swish exactly with serial MMAs
  (since 2026-12-20 the wgmma kernels default to "tanh" and "overlap")."""
  if d.get("env") in envs.MJX_TASKS and "solver" not in (d.get("env_options") or {}):
    d = {**d, "env_options": {**(d.get("env_options") or {}), "solver": "brax"}}
  planner = d.get("planner")
  if isinstance(planner, dict) and not {"swish", "mma"} <= planner.keys():
    d = {**d, "planner": {"swish": "exact", "mma": "serial", **planner}}
  return d


def metrics_at_delay(metrics: dict, config: TrainConfig, delay: int) -> dict:
  """A trial's metrics restricted to the runs at ``delay`` (for a sweep; see module doc).

  ``eval/returns`` keeps those runs', ``eval/return_mean``/``_std`` are recomputed over them
  and ``train/delay`` is ``delay``; the other entries (time, model and planner averages) stay
  those of the whole batched computation.
  """
  if delay not in (config.delays or (config.delay,)):
    raise ValueError(f"no runs at delay {delay}; the run's delays: "
                     f"{list(config.delays or (config.delay,))}")
  pick = np.asarray(config.run_delays) == delay
  returns = np.asarray(metrics["eval/returns"])[pick]
  return {**metrics, "eval/returns": returns.tolist(), "eval/return_mean": float(returns.mean()),
          "eval/return_std": float(returns.std()), "train/delay": delay}


def check_particles_split(planner, ensemble) -> None:
  """Raises ValueError where trajectory sampling (TS1, TSinf) cannot give each of the model's
  elite members the same number of particles: caught here, before the random trial, rather
  than when the first plan is traced."""
  mode = canonical_propagation(planner.propagation)
  if mode in ("ts1", "tsinf") and planner.particles % ensemble.elites:
    raise ValueError(f"particles ({planner.particles}) must be a multiple of the ensemble's "
                     f"elite members ({ensemble.elites}) for {mode}: use --particles "
                     f"{ensemble.elites * max(1, round(planner.particles / ensemble.elites))} "
                     "or --propagation expectation")


def check_horizon_covers(planner, lag: int) -> None:
  """Raises ValueError where a horizon that counts the pending steps (the paper's
  ``horizon_includes_delay``) leaves no optimised action to score at a lag of ``lag`` steps
  (the action delay plus any observation delay)."""
  if planner.horizon_includes_delay and lag >= planner.horizon:
    raise ValueError(f"the planning horizon ({planner.horizon}) counts the {lag} pending steps, "
                     f"so it leaves no optimised action to score: use a horizon above {lag}")
