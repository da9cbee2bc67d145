"""What the DATS prefix's loops cost: planner ms per action with the prefix rolled over the
delay's steps only (``planner.rollout_prefix`` since 2026-12-21), in a traced-length loop
("traced") or, where ``min_delay`` bounds the delay, a fixed-length scan ("static"), and with
the masked scan over the whole buffer ("masked": what it did before, and what the Mosaic GPU
interpreter's kernels still do), in one process.

    python benchmarks/prefix_loop.py --out prefix.jsonl                # walker2d TSinf, GPU
    python benchmarks/prefix_loop.py --small --out prefix.jsonl        # CPU smoke run

Each ``--case`` (JSON, ``benchmarking.planner_case`` keys; default: walker2d TSinf with
``wgmma-rollout`` bf16 at 128 rows, n = 4) is timed for each ``--max-delay`` (the buffer's
rows D; default 4 and 16, the benchmarks' default) with each loop: one JSON line each, with
``prefix_loop`` "traced", "static" (``min_delay`` = the case's delay) or "masked". The plans are the same either way
(``tests/test_planner.py``).
"""

import argparse
import json
import sys

from dats_jax import benchmarking
from dats_jax.planning import planner as planner_module


def masked_propagators(masked: bool):
  """Makes the planner's model propagators roll the masked full-buffer scan (``masked``) or
  the traced-length loop; returns a function that undoes it."""
  original = planner_module.make_model_propagator

  def make(*args, **kwargs):
    prop = original(*args, **kwargs)
    if masked:
      prop.static_loops_only = True
    return prop

  planner_module.make_model_propagator = make
  return lambda: setattr(planner_module, "make_model_propagator", original)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU sizes, XLA propagator")
  ap.add_argument("--case", action="append", type=json.loads, default=[])
  ap.add_argument("--max-delay", type=int, nargs="+", default=[4, 16])
  ap.add_argument("--out", help="JSON lines, appended as cases finish")
  args = ap.parse_args(argv)
  size = (dict(population=50, elites=5, iterations=2, hidden=(32, 32), horizon=10)
          if args.small else {})
  cases = args.case or [
      dict(propagation="tsinf", particles=5 if args.small else 20, delay=4,
           **({} if args.small else dict(kernel="wgmma-rollout", compute_dtype="bfloat16",
                                         block_rows=128)))]
  env = benchmarking.environment()
  for case in cases:
    for d in args.max_delay:
      for loop in ("traced", "static", "masked"):
        undo = masked_propagators(loop == "masked")
        bound = {"min_delay": case.get("delay", 4)} if loop == "static" else {}
        try:
          row = benchmarking.planner_throughput(repeats=3 if args.small else 20,
                                                **{**size, **case, **bound, "max_delay": d})
          row.pop("output", None)
        except Exception as e:  # noqa: BLE001 - a failing case is a result
          row = {**case, "max_delay": d, "error": f"{type(e).__name__}: {str(e)[:400]}"}
        finally:
          undo()
        row = {"part": "prefix_loop", "prefix_loop": loop, **row, "environment": env}
        print(f"prefix_loop {loop:6s} D {d:2d} {case}: "
              f"{row.get('ms_per_action', float('nan')):.3f} ms  "
              f"compile {row.get('compile_s', float('nan')):.1f} s {row.get('error', '')}",
              flush=True)
        if args.out:
          with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
