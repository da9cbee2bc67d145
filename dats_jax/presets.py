"""Per-task hyperparameters: ``paper`` (the paper's code, facts.md) and ``quick`` (a CPU run).

``paper``: ensemble 5 x 4 x 200 swish with the paper's weight decays, Adam 1e-3, 5 epochs,
batch 32; CEM 500 / 50 elites / 5 iterations / alpha 0.1; the ensemble mean with one particle
("E"), as the paper's scripts ran; planning horizons that count the pending steps (pendulum 50,
cartpole 60, walker2d and ant 30); 50 trials of 200 steps or 300 trials of 1000.

``quick``: the same algorithm at sizes a 2-core CPU runs in minutes (TS1 with 5 particles).
Every value can be overridden on the command line.
"""

from __future__ import annotations

import copy

_PAPER_ENSEMBLE = dict(ensemble_size=5, hidden_sizes=(200, 200, 200, 200),
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4), learning_rate=1e-3,
                       batch_size=32, epochs=5)
_PAPER_CEM = dict(population=500, elites=50, iterations=5, alpha=0.1, particles=1,
                  propagation="expectation", horizon_includes_delay=True)
_QUICK_ENSEMBLE = dict(ensemble_size=5, hidden_sizes=(64, 64, 64),
                       weight_decays=(2.5e-5, 5e-5, 7.5e-5, 1e-4), learning_rate=1e-3,
                       batch_size=32, epochs=5)
_QUICK_CEM = dict(population=100, elites=10, iterations=3, alpha=0.1, particles=5,
                  propagation="ts1", horizon_includes_delay=True)

_HORIZON = {"pendulum": 50, "pendulum-mbbl": 50, "cartpole": 60}
_LONG = dict(trials=300)          # MuJoCo tasks: 300 trials of 1000 steps
_SHORT = dict(trials=50)          # classic tasks: 50 trials of 200 steps


def preset(name: str, env: str) -> dict:
  """TrainConfig keyword arguments for ``env`` under preset ``name`` ('paper' or 'quick')."""
  if name not in PRESETS:
    raise ValueError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
  classic = env in _HORIZON
  if name == "paper":
    out = dict(_SHORT if classic else _LONG)
    out["ensemble"] = dict(_PAPER_ENSEMBLE)
    out["planner"] = dict(_PAPER_CEM, horizon=_HORIZON.get(env, 30))
  else:
    out = dict(trials=10) if classic else dict(trials=3, episode_length=200)
    out["ensemble"] = dict(_QUICK_ENSEMBLE)
    out["planner"] = dict(_QUICK_CEM, horizon=25 if classic else 15)
  return copy.deepcopy(out)


PRESETS = ("quick", "paper")
