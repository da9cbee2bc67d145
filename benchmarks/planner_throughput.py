"""Planner throughput: milliseconds per planned action, model transitions per second.

    python benchmarks/planner_throughput.py                # the paper's sizes (use a GPU)
    python benchmarks/planner_throughput.py --small        # CPU-sized smoke benchmark
    python benchmarks/planner_throughput.py --out results.json

Compile time is reported apart from run time; device, versions and commit go in the JSON.
"""

import argparse
import sys

from dats_jax import benchmarking


def cases(small: bool, seeds: list[int]):
  if small:
    base = dict(population=50, elites=5, iterations=2, hidden=(32, 32), repeats=3)
    for problem in ("pendulum", "walker2d"):
      yield dict(problem=problem, propagation="ts1", particles=5, horizon=10, **base)
      yield dict(problem=problem, propagation="expectation", particles=1, horizon=10, **base)
    return
  for problem in ("pendulum", "walker2d"):
    for prop, p in (("ts1", 20), ("tsinf", 20), ("expectation", 1)):
      yield dict(problem=problem, propagation=prop, particles=p)
  for s in seeds:
    yield dict(problem="walker2d", propagation="ts1", particles=20, seeds=s,
               repeats=3 if s >= 10 else 10)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU-sized problems")
  ap.add_argument("--seeds", type=int, nargs="*", default=[10, 100],
                  help="vmapped seed counts timed on walker2d-sized TS1 (full sizes only)")
  ap.add_argument("--out", help="write the JSON here (default: stdout only)")
  args = ap.parse_args(argv)
  results = []
  for case in cases(args.small, args.seeds):
    r = benchmarking.planner_throughput(**case)
    results.append(r)
    print(f"{r['problem']:9s} {r['propagation']:11s} P={r['particles']:<3d} "
          f"seeds={r['seeds']:<4d} {r['ms_per_call']:9.2f} ms/call "
          f"{r['ms_per_action']:8.3f} ms/action  compile {r['compile_s']:6.1f} s  "
          f"{r['model_transitions_per_s']:.3g} transitions/s", file=sys.stderr, flush=True)
  print(benchmarking.write_record("planner_throughput", args.out, results=results))


if __name__ == "__main__":
  main()
