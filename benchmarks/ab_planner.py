"""Planner cases timed in turn in one process, to rank options a few percent apart.

    python benchmarks/ab_planner.py --case '{"kernel": "wgmma-rollout", ...}' --case '{...}' \\
        --rounds 6 --repeats 20 --out ab.jsonl
    python benchmarks/ab_planner.py --small          # CPU smoke run: two XLA cases

Each case is a set of :func:`dats_jax.benchmarking.planner_case` keys (PlannerConfig fields,
kernel options included) over ``--base`` (default: the walker2d target problem, TSinf, P 20,
the n = 4 prefix as a run at delay 4 plans it: a 4-action buffer, min_delay 4). All cases are
compiled first, then each round times every case ``--repeats`` times, in an order rotated by
one each round (:func:`dats_jax.benchmarking.time_interleaved`). On H100s a kernel's median
sat up to 23% above its least run, more than the options differ; interleaved, a drift falls on
all cases alike. One JSON line per case: its config, compile s, median and least ms per call
over all rounds, each round's median, ms per plan (a call's median over its
``plans_per_call``: e.g. ``{"plans_per_call": 10}`` plans 10 actions in one device loop, as a
trial does), and its ratio to the first case per plan (median, and how many rounds it was
faster in). Cases whose plans should agree can be checked with
``--same-actions TOL``: the largest difference of each case's planned actions from the first
case's is recorded (of the first plan where a case plans several a call), and the exit
status is 1 if any exceeds TOL.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np

from dats_jax import benchmarking

TARGET = {"problem": "walker2d", "propagation": "tsinf", "particles": 20, "delay": 4,
          "max_delay": 4, "min_delay": 4, "compute_dtype": "bfloat16",
          "kernel": "wgmma-rollout", "block_rows": 128}
SMALL = {"problem": "pendulum", "propagation": "tsinf", "particles": 5, "delay": 2,
         "max_delay": 2, "min_delay": 2, "population": 32, "elites": 4, "iterations": 2,
         "hidden": (16, 16), "horizon": 8}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--case", action="append", type=json.loads, default=[],
                  help="planner_case keys over --base (JSON object); two or more")
  ap.add_argument("--base", type=json.loads, default=None,
                  help="the keys every case starts from (default: the walker2d target)")
  ap.add_argument("--small", action="store_true", help="CPU sizes, two XLA unroll cases")
  ap.add_argument("--rounds", type=int, default=6)
  ap.add_argument("--repeats", type=int, default=20)
  ap.add_argument("--same-actions", type=float, default=None, metavar="TOL")
  ap.add_argument("--out", help="JSON lines, one per case")
  args = ap.parse_args(argv)
  base = args.base if args.base is not None else (SMALL if args.small else TARGET)
  cases = args.case or ([{"unroll": 1}, {"unroll": 2}] if args.small else [])
  if len(cases) < 2:
    ap.error("give two or more --case (or --small)")
  if "hidden" in base:
    base = {**base, "hidden": tuple(base["hidden"])}
  built = [benchmarking.planner_case(**{**base, **c}) for c in cases]
  timed = benchmarking.time_interleaved([(fn, a) for fn, a, _ in built], rounds=args.rounds,
                                        repeats=args.repeats)
  env = benchmarking.environment()
  # a call plans plans_per_call actions (a device loop); cases are compared per plan
  per = [t["run_ms_median"] / info["plans_per_call"] for (_, _, info), t in zip(built, timed)]
  rounds = [[m / info["plans_per_call"] for m in t["round_ms_medians"]]
            for (_, _, info), t in zip(built, timed)]
  def first_plan(t, info):              # several plans a call: the first is the one compared
    out = np.asarray(t["output"], np.float32)
    return out[0] if info["plans_per_call"] > 1 else out

  ref = first_plan(timed[0], built[0][2])
  worst = 0.0
  rows = []
  for i, (case, (_, _, info), t) in enumerate(zip(cases, built, timed)):
    out = first_plan(t, info)
    diff = float(np.max(np.abs(out - ref)))
    worst = max(worst, diff)
    faster = sum(a < b for a, b in zip(rounds[i], rounds[0]))
    row = {"part": "ab_planner", "case": case, **info,
           **{k: v for k, v in t.items() if k != "output"},
           "ms_per_plan": per[i], "ratio_to_first": per[i] / per[0],
           "rounds_faster_than_first": faster,
           "max_action_diff_from_first": diff, "environment": env}
    rows.append(row)
    print(f"ab {json.dumps(case)}: {per[i]:.3f} ms a plan ({t['run_ms_median']:.3f} a call of "
          f"{info['plans_per_call']}, min {t['run_ms_min']:.3f}), "
          f"x{row['ratio_to_first']:.3f} of the first, faster in {faster}/{args.rounds} rounds,"
          f" compile {t['compile_s']:.1f} s, actions within {diff:.2e}", flush=True)
  if args.out:
    with open(args.out, "a") as f:
      for row in rows:
        f.write(json.dumps(row) + "\n")
  if args.same_actions is not None and worst > args.same_actions:
    print(f"actions differ by {worst:.2e} > {args.same_actions:.2e}", file=sys.stderr)
    return 1
  return 0


if __name__ == "__main__":
  sys.exit(main())
