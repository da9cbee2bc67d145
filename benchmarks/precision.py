"""Planner speed and plan quality by matmul precision (issue: GPU performance).

    python benchmarks/precision.py            # walker2d-sized problem: default, highest, bf16
    python benchmarks/precision.py --small    # CPU smoke run
    # plans only, with a model trained on walker2d-mbbl's random-action transitions, for bf16
    # and fp8 operands (emulated on the XLA layers; about 4 minutes a type on a 2-core CPU):
    python benchmarks/precision.py --checks-only --trained walker2d-mbbl --propagations tsinf \\
        --dtypes bfloat16 float8_e4m3fn float8_e5m2

The checks (``benchmarking.precision_check``) plan each start state with full-float32 matmuls
and with the reduced operand type from the same key, and score both plans, and a second
float32 plan from another key, with the float32 model. A fresh model's predictions are about
0.005 in size, so its plans barely depend on the model's precision: ``--trained TASK`` plans
with a model fitted to TASK (``benchmarking.trained_model``), its reward, and start states it
visited.
"""

import argparse
import sys

from dats_jax import benchmarking


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--out")
  ap.add_argument("--checks-only", action="store_true", help="skip the timings")
  ap.add_argument("--trained", metavar="TASK",
                  help="check plans with a model trained on TASK's random-action transitions "
                       "(walker2d-mbbl for the walker2d problem, pendulum for pendulum)")
  ap.add_argument("--transitions", type=int, default=10_000,
                  help="--trained: transitions to train on")
  ap.add_argument("--epochs", type=int, default=20, help="--trained: training epochs")
  ap.add_argument("--dtypes", nargs="+", default=["bfloat16"],
                  help="operand types to check against float32 (bfloat16, float8_e4m3fn, "
                       "float8_e5m2)")
  ap.add_argument("--propagations", nargs="+", default=["ts1", "expectation"])
  ap.add_argument("--blind", action="store_true",
                  help="a control: also plan with a fresh (untrained) model, scored alike, to "
                       "show how large a gap the check sees for a model that knows nothing")
  ap.add_argument("--cases", type=int, default=None, help="start states (default 8; 3 small)")
  args = ap.parse_args(argv)
  size = dict(population=50, elites=5, iterations=2, hidden=(32, 32)) if args.small else {}
  problem = "pendulum" if args.trained == "pendulum" else "walker2d"
  timing, checks = [], []
  for prop, p in (() if args.checks_only else (("ts1", 20), ("tsinf", 20), ("expectation", 1))):
    if args.small:
      p = min(p, 5)
    for dtype, prec in (("float32", "highest"), ("float32", None), ("bfloat16", None)):
      r = benchmarking.planner_throughput(problem="walker2d", propagation=prop, particles=p,
                                          compute_dtype=dtype, matmul_precision=prec,
                                          repeats=3 if args.small else 10, **size)
      timing.append(r)
      print(f"{prop:11s} {dtype:8s} {r['matmul_precision']:8s} {r['ms_per_action']:8.3f} ms",
            file=sys.stderr, flush=True)
  trained = None
  if args.trained:
    trained = benchmarking.trained_model(
        args.trained, transitions=min(args.transitions, 2000) if args.small else args.transitions,
        envs=20 if args.small else 50, epochs=args.epochs,
        hidden=size.get("hidden", (200, 200, 200, 200)))
    print(f"model trained on {args.trained}: held-out squared error "
          f"{trained.heldout_rel_mse:.4f} of the targets' variance", file=sys.stderr, flush=True)
  for prop in args.propagations:
    p = 1 if prop == "expectation" else 20
    for dtype in args.dtypes:
      c = benchmarking.precision_check(
          problem=problem, propagation=prop, particles=min(p, 5) if args.small else p,
          compute_dtype=dtype, cases=args.cases or (3 if args.small else 8), trained=trained,
          blind=args.blind, **size)
      checks.append(c)
      print(f"check {prop} {dtype}: action diff {c['max_action_diff']:.3f} "
            f"(f32 vs f32 {c['max_action_diff_float32_vs_float32']:.3f}), return gap "
            f"{c['mean_return_abs_gap']:.3f} (f32 vs f32 "
            f"{c['mean_return_abs_gap_float32_vs_float32']:.3f}; mean |return| "
            f"{c['mean_abs_return']:.3f}), targets' error {c['target_mean_abs_error']:.2e} "
            f"(mean |target| {c['target_mean_abs']:.3f})"
            + (f"; a fresh model's plans: {c['mean_return_abs_gap_blind']:.3f}"
               if args.blind else ""), file=sys.stderr, flush=True)
  print(benchmarking.write_record("precision", args.out, timing=timing, checks=checks))


if __name__ == "__main__":
  main()
