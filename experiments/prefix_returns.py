"""Per-trial returns over each episode's first K steps, from a run folder's checkpoint.

A 1000-step Walker2d return mixes walking with lying on the floor after a fall; the return over
the first K steps tells whether the agent walked at all, and is comparable with a run of K-step
episodes. The rewards are recomputed from the replay buffer's transitions with the task's own
reward function (the one the planner scores with), so only tasks whose episodes never end
early (every trial adds T rows) are accepted.

  python experiments/prefix_returns.py RUN_DIR [--steps 200]

Writes RUN_DIR/prefix_returns.csv (trial, run, delay, return, first_K) and prints per-delay means
over blocks of trials.
"""

from __future__ import annotations

import argparse
import csv
import json
import pathlib
import sys

import numpy as np

from dats_jax.config import TrainConfig
from dats_jax.trainer import make_experiment


def prefix_returns(run_dir: pathlib.Path, steps: int):
  """([runs, trials, T] rewards, [runs] delays) from the checkpoint in ``run_dir``."""
  cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
  exp = make_experiment(cfg)
  state = exp.load_checkpoint(run_dir / "checkpoint.msgpack")
  T, done = exp.T, state.trial
  size = np.asarray(state.buffer.size)
  if not np.all(size == done * T):
    raise SystemExit(f"{run_dir}: buffer sizes {size.tolist()} are not {done} trials x {T} "
                     "steps (episodes that end early cannot be cut into trials here)")
  if not 0 < steps <= T:
    raise SystemExit(f"--steps must be in [1, {T}], got {steps}")
  rows = done * T
  b = state.buffer
  r = exp.task.reward_fn(b.obs[:, :rows], b.action[:, :rows], b.next_obs[:, :rows])
  return np.asarray(r).reshape(-1, done, T), np.asarray(cfg.run_delays)


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("run_dir", type=pathlib.Path)
  ap.add_argument("--steps", type=int, default=200, help="K: the prefix length (default 200)")
  ap.add_argument("--block", type=int, default=5, help="trials per printed mean (default 5)")
  args = ap.parse_args(argv)
  r, delays = prefix_returns(args.run_dir, args.steps)
  full, first = r.sum(-1), r[:, :, : args.steps].sum(-1)
  out = args.run_dir / "prefix_returns.csv"
  with open(out, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["trial", "run", "delay", "return", f"first_{args.steps}"])
    for run in range(r.shape[0]):
      for t in range(r.shape[1]):
        w.writerow([t, run, int(delays[run]), f"{full[run, t]:.2f}", f"{first[run, t]:.2f}"])
  print(f"{out}: {r.shape[1]} trials x {r.shape[0]} runs; means over trials (first "
        f"{args.steps} steps | whole episode)")
  for n in sorted(set(delays.tolist())):
    sel = delays == n
    for lo in range(1, r.shape[1], args.block):
      hi = min(lo + args.block, r.shape[1])
      print(f"  n = {n:2d}, trials {lo:2d}-{hi - 1:2d}: {first[sel, lo:hi].mean():8.1f} | "
            f"{full[sel, lo:hi].mean():8.1f}")
  return 0


if __name__ == "__main__":
  sys.exit(main())
