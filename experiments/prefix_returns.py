"""Per-trial returns over each episode's first K steps, from a run folder's checkpoint.

A 1000-step Walker2d return mixes walking with lying on the floor after a fall; the return over
the first K steps tells whether the agent walked at all, and is comparable with a run of K-step
episodes. The rewards are recomputed from the replay buffer's transitions with the task's own
reward function (the one the planner scores with), so only tasks whose episodes never end
early (every trial adds T rows) are accepted.

  python experiments/prefix_returns.py RUN_DIR [--steps 200] [--segments] [--falls]

Writes RUN_DIR/prefix_returns.csv (trial, run, delay, return, first_K; with --segments also the
return of every K-step segment, seg_0 .. seg_{T/K-1}; with --falls the step each episode falls,
fall: the first step whose ``--window``-step mean reward is below ``--fallen``, -1 if none) and
prints per-delay means over blocks of trials (and, with --segments, each segment's mean over the
last block; with --falls, the sorted fall steps of the last block's episodes);
RUN_DIR/prefix_returns.png plots both returns per delay.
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

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from replan_horizon import first_below  # noqa: E402  (a sibling script)


def load_full_trials(run_dir: pathlib.Path):
  """(config, experiment, state) of the run in ``run_dir``, whose buffer holds each finished
  trial's T rows in order (SystemExit otherwise)."""
  cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
  exp = make_experiment(cfg)
  state = exp.load_checkpoint(run_dir / "checkpoint.msgpack")
  size = np.asarray(state.buffer.size)
  if not np.all(size == state.trial * exp.T):
    raise SystemExit(f"{run_dir}: buffer sizes {size.tolist()} are not {state.trial} trials x "
                     f"{exp.T} steps (episodes that end early cannot be cut into trials here)")
  return cfg, exp, state


def prefix_returns(run_dir: pathlib.Path, steps: int):
  """([runs, trials, T] rewards, [runs] delays) from the checkpoint in ``run_dir``."""
  cfg, exp, state = load_full_trials(run_dir)
  T, done = exp.T, state.trial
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
  ap.add_argument("--segments", action="store_true",
                  help="also every K-step segment's return (K must divide the episode length)")
  ap.add_argument("--falls", action="store_true",
                  help="also the step each episode falls (see --window, --fallen)")
  ap.add_argument("--window", type=int, default=50, help="--falls: steps averaged (default 50)")
  ap.add_argument("--fallen", type=float, default=-2.0,
                  help="--falls: the mean reward below which the walker lies (default -2)")
  args = ap.parse_args(argv)
  r, delays = prefix_returns(args.run_dir, args.steps)
  full, first = r.sum(-1), r[:, :, : args.steps].sum(-1)
  n_seg = r.shape[2] // args.steps if args.segments else 0
  if args.segments and r.shape[2] % args.steps:
    raise SystemExit(f"--segments: --steps {args.steps} does not divide the episode length "
                     f"{r.shape[2]}")
  seg = r.reshape(*r.shape[:2], n_seg, args.steps).sum(-1) if n_seg else None
  falls = None
  if args.falls:
    falls = np.array([[-1 if (f := first_below(ep, args.window, args.fallen)) is None else f
                       for ep in run] for run in r])
  out = args.run_dir / "prefix_returns.csv"
  with open(out, "w", newline="") as f:
    w = csv.writer(f)
    w.writerow(["trial", "run", "delay", "return", f"first_{args.steps}"]
               + [f"seg_{i}" for i in range(n_seg)] + (["fall"] if args.falls else []))
    for run in range(r.shape[0]):
      for t in range(r.shape[1]):
        segs = [f"{x:.2f}" for x in seg[run, t]] if n_seg else []
        w.writerow([t, run, int(delays[run]), f"{full[run, t]:.2f}", f"{first[run, t]:.2f}"]
                   + segs + ([int(falls[run, t])] if args.falls else []))
  print(f"{out}: {r.shape[1]} trials x {r.shape[0]} runs; means over trials (first "
        f"{args.steps} steps | whole episode)")
  for n in sorted(set(delays.tolist())):
    sel = delays == n
    for lo in range(1, r.shape[1], args.block):
      hi = min(lo + args.block, r.shape[1])
      print(f"  n = {n:2d}, trials {lo:2d}-{hi - 1:2d}: {first[sel, lo:hi].mean():8.1f} | "
            f"{full[sel, lo:hi].mean():8.1f}")
    if n_seg:
      lo = max(r.shape[1] - args.block, 1)
      means = " ".join(f"{x:.1f}" for x in seg[sel, lo:].mean((0, 1)))
      print(f"  n = {n:2d}, trials {lo}-{r.shape[1] - 1}, each {args.steps}-step segment: {means}")
    if args.falls:
      lo = max(r.shape[1] - args.block, 1)
      print(f"  n = {n:2d}, trials {lo}-{r.shape[1] - 1}, fall steps (-1: none): "
            f"{sorted(falls[sel, lo:].ravel().tolist())}")
  _plot(args.run_dir / "prefix_returns.png", first, full, delays, args.steps)
  return 0


def _plot(path, first, full, delays, steps):
  """Per delay: the first K steps' return and the whole episode's, mean +- std over seeds."""
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, 2, figsize=(10, 3.8), sharex=True)
  x = np.arange(first.shape[1])
  for ax, y, title in ((axes[0], first, f"return over the first {steps} steps"),
                       (axes[1], full, "return over the whole episode")):
    for n in sorted(set(delays.tolist())):
      m, sd = y[delays == n].mean(0), y[delays == n].std(0)
      ax.plot(x, m, marker=".", label=f"n={n}, {int((delays == n).sum())} seeds")
      ax.fill_between(x, m - sd, m + sd, alpha=0.2)
    ax.set_title(title, fontsize=10)
  finish_axes(fig, axes, path, "trial (0: random actions)", "return (mean +- std over seeds)")


def finish_axes(fig, axes, path, xlabel: str, ylabel: str, log: bool = False):
  """Labels, grid (and a log y scale) on a row of ``axes``, the legend on the first; saves the
  figure to ``path`` and closes it (the diagnostic scripts' figures)."""
  import matplotlib.pyplot as plt
  for ax in axes:
    if log:
      ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.grid(alpha=0.3)
  axes[0].set_ylabel(ylabel)
  axes[0].legend(fontsize=8)
  fig.tight_layout()
  fig.savefig(path, dpi=110)
  plt.close(fig)


if __name__ == "__main__":
  sys.exit(main())
