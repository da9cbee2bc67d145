"""``dats-jax stats``: the figures RESULTS.md quotes, computed from run folders.

For each curve (a run, a sweep's delay, or with ``--pool-seeds`` the runs that differ only in
their seeds): the mean return over trial windows (per seed, then the mean and std of those K
per-seed means), the final trial's mean and std over seeds, how many episodes of the last window
score above a threshold, and the first trial whose mean over seeds does.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dats_jax.cli.train import UsageError, load_curves


def parse_window(text: str) -> tuple[int, int]:
  """'41-50' -> (41, 50); '7' -> (7, 7); trials are numbered as in metrics.jsonl (0 = random)."""
  try:
    a, _, b = text.partition("-")
    lo, hi = int(a), int(b or a)
  except ValueError:
    raise UsageError(f"a trial window is FIRST-LAST or one trial, got {text!r}") from None
  if lo < 0 or hi < lo:
    raise UsageError(f"trial window {text!r} must run forward from trial 0 or later")
  return lo, hi


def returns_by_trial(rows: list[dict]) -> np.ndarray:
  """The per-seed returns of the rows that hold them, as (T + 1, K): row t is trial t.
  Raises UsageError when a trial is missing (the windows would silently shift)."""
  by_trial = {r["trial"]: r["eval/returns"] for r in rows if "eval/returns" in r}
  if not by_trial:
    raise UsageError("no evaluated trial in the run")
  missing = sorted(set(range(max(by_trial) + 1)) - set(by_trial))
  if missing:
    raise UsageError(f"trials {missing[:5]} are missing from metrics.jsonl")
  return np.asarray([by_trial[t] for t in range(max(by_trial) + 1)], float)


def window_stats(returns: np.ndarray, windows: list[tuple[int, int]],
                 above: float = 0.0) -> dict:
  """The figures of one curve from its (T + 1, K) per-seed returns: for each (first, last)
  window (inclusive) the K per-seed means with their mean and std, and the episodes above
  ``above``; the final trial's mean and std; the first trial after the random one whose mean
  over seeds is above ``above`` (None if none); the random trial's and the best episodes per
  seed. Raises UsageError for a window past the last trial."""
  last = returns.shape[0] - 1
  out = {"seeds": int(returns.shape[1]), "last_trial": last, "above": above, "windows": []}
  for lo, hi in windows:
    if hi > last:
      raise UsageError(f"trial window {lo}-{hi} runs past the last trial ({last})")
    block = returns[lo:hi + 1]
    per_seed = block.mean(0)
    out["windows"].append({"trials": [lo, hi], "mean": float(per_seed.mean()),
                           "std": float(per_seed.std()), "per_seed": per_seed.tolist(),
                           "episodes_above": int((block > above).sum()),
                           "episodes": int(block.size)})
  out["final"] = {"trial": last, "mean": float(returns[-1].mean()),
                  "std": float(returns[-1].std())}
  means = returns[1:].mean(1)
  hits = np.nonzero(means > above)[0]
  out["first_trial_above"] = int(hits[0]) + 1 if hits.size else None
  out["random"] = returns[0].tolist()
  out["best"] = returns.max(0).tolist()
  return out


def format_table(results: list[tuple[str, dict]]) -> str:
  """A Markdown table of :func:`window_stats` results, one row per curve."""
  if not results:
    return ""
  windows = [w["trials"] for w in results[0][1]["windows"]]
  above = results[0][1]["above"]
  head = (["curve", "seeds"] + [f"trials {a}-{b}" for a, b in windows]
          + ["final trial", f"episodes > {above:g} (last window)",
             f"first trial with mean > {above:g}"])
  lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
  for label, s in results:
    cells = [label, str(s["seeds"])]
    for w in s["windows"]:
      seeds = ", ".join(f"{x:.1f}" for x in w["per_seed"])
      cells.append(f"{w['mean']:.1f} ± {w['std']:.1f} ({seeds})" if s["seeds"] > 1
                   else f"{w['mean']:.1f}")
    f = s["final"]
    cells.append(f"{f['mean']:.1f} ± {f['std']:.1f} (trial {f['trial']})")
    w = s["windows"][-1]
    cells.append(f"{w['episodes_above']} of {w['episodes']}")
    cells.append(str(s["first_trial_above"]) if s["first_trial_above"] is not None else "never")
    lines.append("| " + " | ".join(cells) + " |")
  return "\n".join(lines)


def cmd_stats(args) -> int:
  windows = [parse_window(w) for w in args.trials] if args.trials else None
  results = []
  for label, _, rows in load_curves(args.runs, args.pool_seeds):
    try:
      returns = returns_by_trial(rows)
      last = returns.shape[0] - 1
      stats = window_stats(returns, windows or [(max(1, last - 9), last)], args.above)
    except UsageError as err:
      raise UsageError(f"{label}: {err}") from None
    results.append((label, stats))
  if args.json:
    Path(args.json).write_text(json.dumps(
        [{"curve": label, **s} for label, s in results], indent=1) + "\n")
  print(format_table(results))
  return 0


def add_parser(sub):
  p = sub.add_parser("stats", help="mean returns over trial windows of run folders (a table)",
                     description="For each run (a sweep: each delay; with --pool-seeds: the "
                     "runs that differ only in --seed, together) prints a Markdown table: the "
                     "mean return over each trial window with its std over seeds and the "
                     "per-seed means, the final trial, the episodes of the last window above "
                     "--above, and the first trial whose mean over seeds is above it.")
  p.add_argument("runs", nargs="+", metavar="DIR")
  p.add_argument("--trials", nargs="+", metavar="A-B",
                 help="trial windows, inclusive, trial 0 the random one (default: the last 10)")
  p.add_argument("--above", type=float, default=0.0,
                 help="return threshold for the episode count and the first trial (default 0)")
  p.add_argument("--pool-seeds", action="store_true",
                 help="merge the runs that differ only in --seed (as `plot --pool-seeds`)")
  p.add_argument("--json", metavar="FILE", help="also write the figures as JSON to FILE")
  p.set_defaults(func=cmd_stats)
  return p
