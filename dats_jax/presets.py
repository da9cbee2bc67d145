"""Per-task hyperparameters: ``paper`` (the paper's code, facts.md) and ``quick`` (a CPU run).

``paper``: ensemble 5 x 4 x 200 swish with the paper's weight decays, Adam 1e-3, 5 epochs,
batch 32; CEM 500 / 50 elites / 5 iterations / alpha 0.1; the ensemble mean with one particle
("E"), as the paper's scripts ran; planning horizons that count the pending steps (pendulum 50,
cartpole 60, walker2d and ant 30); 50 trials of 200 steps or 300 trials of 1000.

``quick``: the same algorithm at sizes a 2-core CPU runs in minutes (TS1 with 5 particles).

Model-free baselines (``sac``, ``sac-aug``, ``rtac``) take SAC's usual sizes under ``paper``
(2 x 256, Adam 3e-4, batch 256, one update per step) and 2 x 128 with 30 trials under ``quick``.
Every value can be overridden on the command line.
"""

from __future__ import annotations

import copy

_PAPER_ENSEMBLE = dict(ensemble_size=5, hidden_sizes=(200, 200, 200, 200),
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), learning_rate=1e-3,
                       batch_size=32, epochs=5)
_KERNEL_DEFAULTS = dict(swish=None, mma=None)   # each kernel's own (a config without them is old)
_PAPER_CEM = dict(population=500, elites=50, iterations=5, alpha=0.1, particles=1,
                  propagation="expectation", horizon_includes_delay=True, **_KERNEL_DEFAULTS)
_QUICK_ENSEMBLE = dict(ensemble_size=5, hidden_sizes=(64, 64, 64),
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 1e-4), learning_rate=1e-3,
                       batch_size=32, epochs=5)
_QUICK_CEM = dict(population=100, elites=10, iterations=3, alpha=0.1, particles=5,
                  propagation="ts1", horizon_includes_delay=True, **_KERNEL_DEFAULTS)

_HORIZON = {"pendulum": 50, "pendulum-mbbl": 50, "cartpole": 60}
_LONG = dict(trials=300)          # MuJoCo tasks: 300 trials of 1000 steps
_SHORT = dict(trials=50)          # classic tasks: 50 trials of 200 steps


# Model-free baselines: SAC's usual sizes for `paper`, smaller networks for `quick`.
_PAPER_SAC = dict(hidden_sizes=(256, 256), learning_rate=3e-4, batch_size=256, num_envs=1,
                  updates_per_step=1)
_QUICK_SAC = dict(hidden_sizes=(128, 128), learning_rate=1e-3, batch_size=128, num_envs=1,
                  updates_per_step=1)


def preset(name: str, env: str, algo: str = "dats") -> dict:
  """TrainConfig keyword arguments for ``env`` under preset ``name`` ('paper' or 'quick')."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
  classic = env in _HORIZON
  if name == "paper":
    out = dict(_SHORT if classic else _LONG)
    out["ensemble"] = dict(_PAPER_ENSEMBLE)
    out["planner"] = dict(_PAPER_CEM, horizon=_HORIZON.get(env, 30))
    out["sac"] = dict(_PAPER_SAC)
  else:
    out = dict(trials=10) if classic else dict(trials=3, episode_length=200)
    out["ensemble"] = dict(_QUICK_ENSEMBLE)
    out["planner"] = dict(_QUICK_CEM, horizon=25 if classic else 15)
    out["sac"] = dict(_QUICK_SAC)
    if algo in ("sac", "sac-aug", "rtac") and classic:
      out["trials"] = 30  # cheap trials, but model-free learning needs more of them
  return copy.deepcopy(out)


PRESETS = ("quick", "paper")
