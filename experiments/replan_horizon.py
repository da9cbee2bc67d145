"""Plans one more episode per run with a run's trained models at other planning horizons.

The models stay as the checkpoint has them (no training, no data added); only the planner's
horizon changes, so a difference between horizons is the planner's, not the model's. For each
horizon, every run of the folder (seeds, times the delays of a sweep) plans one episode at its
own delay, with fresh keys. Returns, and the first step at which a ``--window``-step mean reward
falls below ``--fallen`` (lying on the floor, for the walkers; 'none': never).

  python experiments/replan_horizon.py RUN_DIR --horizons 15 30 [--out FILE.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import numpy as np

from dats_jax.config import TrainConfig
from dats_jax.trainer import make_experiment


def first_below(rewards: np.ndarray, window: int, level: float) -> int | None:
  """First step s where mean(rewards[s : s + window]) < level (None: never)."""
  means = np.convolve(rewards, np.ones(window) / window, "valid")
  hit = np.nonzero(means < level)[0]
  return int(hit[0]) if len(hit) else None


def replan(run_dir: pathlib.Path, horizons, seed: int = 0, keys=None):
  """(config, trials done, {horizon: (returns [runs], rewards [runs, T], seconds)}) for the
  checkpoint's models (the ones the last trial planned with); ``keys`` [runs] (default: split
  from ``seed``) drive the episodes."""
  cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
  state = make_experiment(cfg).load_checkpoint(run_dir / "checkpoint.msgpack")
  keys = jax.random.split(jax.random.key(seed), cfg.runs) if keys is None else keys
  return cfg, state.trial, {h: plan_episodes(cfg, state.model, keys, h) for h in horizons}


def plan_episodes(cfg: TrainConfig, model_state, keys, horizon: int | None = None):
  """(returns [runs], rewards [runs, T], seconds with the compile) of one episode per run
  planned by ``cfg``'s planner (at ``horizon`` if given) and delays with ``model_state``
  ([runs] states of ``cfg.ensemble``), driven by ``keys`` [runs]; no training."""
  if horizon is not None:
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, horizon=horizon))
  exp = make_experiment(cfg)
  t0 = time.perf_counter()
  traj, _ = exp._rollout(keys, model_state, exp._delays(None), False)
  rewards = np.asarray(traj.reward)
  return rewards.sum(-1), rewards, time.perf_counter() - t0


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("run_dir", type=pathlib.Path)
  ap.add_argument("--horizons", type=int, nargs="+", required=True)
  ap.add_argument("--seed", type=int, default=12345, help="keys of the new episodes")
  ap.add_argument("--window", type=int, default=50)
  ap.add_argument("--fallen", type=float, default=-2.0)
  ap.add_argument("--out", type=pathlib.Path, default=None,
                  help="JSON path (default RUN_DIR/replan_horizon.json)")
  args = ap.parse_args(argv)
  if min(args.horizons) < 1:
    raise SystemExit("--horizons must be positive")
  cfg, trials, res = replan(args.run_dir, args.horizons, args.seed)
  rows = []
  for h, (returns, rewards, secs) in res.items():
    falls = [first_below(r, args.window, args.fallen) for r in rewards]
    rows.append({"horizon": h, "delays": list(cfg.run_delays), "returns": returns.tolist(),
                 "first_fallen_step": falls, "seconds_with_compile": round(secs, 1)})
    print(f"horizon {h:3d}: returns {np.round(returns, 1).tolist()}, fallen from "
          f"{falls} ({secs:.0f} s with the compile)")
  out = args.out or args.run_dir / "replan_horizon.json"
  out.write_text(json.dumps({"run_dir": str(args.run_dir), "models_after_trial": trials - 1,
                             "seed": args.seed, "window": args.window,
                             "fallen_below": args.fallen, "rows": rows}, indent=1))
  print(f"wrote {out}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
