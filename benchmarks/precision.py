"""Planner speed and plan quality by matmul precision (issue: GPU performance).

    python benchmarks/precision.py            # walker2d-sized problem: default, highest, bf16
    python benchmarks/precision.py --small    # CPU smoke run
"""

import argparse
import sys

from dats_jax import benchmarking


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  size = dict(population=50, elites=5, iterations=2, hidden=(32, 32)) if args.small else {}
  timing, checks = [], []
  for prop, p in (("ts1", 20), ("tsinf", 20), ("expectation", 1)):
    if args.small:
      p = min(p, 5)
    for dtype, prec in (("float32", "highest"), ("float32", None), ("bfloat16", None)):
      r = benchmarking.planner_throughput(problem="walker2d", propagation=prop, particles=p,
                                          compute_dtype=dtype, matmul_precision=prec,
                                          repeats=3 if args.small else 10, **size)
      timing.append(r)
      print(f"{prop:11s} {dtype:8s} {r['matmul_precision']:8s} {r['ms_per_action']:8.3f} ms",
            file=sys.stderr, flush=True)
  for prop, p in (("ts1", 20), ("expectation", 1)):
    c = benchmarking.precision_check(propagation=prop, particles=min(p, 5) if args.small else p,
                                     cases=3 if args.small else 8, **size)
    checks.append(c)
    print(f"check {prop}: action diff {c['max_action_diff']:.3f} "
          f"(f32 vs f32 {c['max_action_diff_float32_vs_float32']:.3f}), return gap "
          f"{c['mean_return_rel_gap']:.4f} (f32 vs f32 "
          f"{c['mean_return_rel_gap_float32_vs_float32']:.4f})", file=sys.stderr, flush=True)
  print(benchmarking.write_record("precision", args.out, timing=timing, checks=checks))


if __name__ == "__main__":
  main()
