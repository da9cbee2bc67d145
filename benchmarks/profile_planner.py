"""Where the planner's time goes, and what each optimisation buys (issue: GPU performance).

    python benchmarks/profile_planner.py --out sweep.jsonl          # walker2d sizes (GPU)
    python benchmarks/profile_planner.py --small --out sweep.jsonl  # CPU smoke run

Two parts, one JSON line per case (written as each finishes, so a cut-off run keeps its rows):
``sweep``: ms per action for the kernel (xla | fused), matmul operand dtype, horizon unroll and
fused-kernel tile sizes, per propagation; ``profile``: kernels launched per plan, their busy
time and the top kernels (jax.profiler trace) for the baseline and the fused variants. A case
that fails (e.g. a Triton tile too large for shared memory) is recorded with its error.
A case's keys are PlannerConfig fields, so a kernel variant (e.g. ``{"kernel": "wgmma",
"swish": "tanh", "mma": "overlap"}``) is timed in the planner before it becomes the default.
"""

import argparse
import json
import sys

from dats_jax import benchmarking


def sweep_cases(small: bool):
  h = 10 if small else 30
  for prop in ("tsinf", "ts1", "expectation"):
    yield dict(propagation=prop)
    yield dict(propagation=prop, unroll=h)
    yield dict(propagation=prop, compute_dtype="bfloat16")
    yield dict(propagation=prop, kernel="fused", compute_dtype="bfloat16")
    yield dict(propagation=prop, kernel="fused", compute_dtype="bfloat16", unroll=h)
    if prop == "tsinf":
      yield dict(propagation=prop, kernel="fused", compute_dtype="float32")
      for rows, warps in ((32, 4), (128, 4), (128, 8), (64, 8)):
        yield dict(propagation=prop, kernel="fused", compute_dtype="bfloat16",
                   block_rows=rows, num_warps=warps)


def profile_cases(small: bool):
  h = 10 if small else 30
  yield dict(propagation="tsinf")
  yield dict(propagation="tsinf", kernel="fused", compute_dtype="bfloat16")
  yield dict(propagation="tsinf", kernel="fused", compute_dtype="bfloat16", unroll=h)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--out", help="JSON lines, appended as cases finish")
  ap.add_argument("--skip-sweep", action="store_true")
  ap.add_argument("--case", action="append", type=json.loads, default=[],
                  help='time only these cases, e.g. \'{"propagation": "ts1", "kernel": "fused"}\''
                       ' (repeatable; no profile part)')
  ap.add_argument("--profile-case", action="append", type=json.loads, default=[],
                  help="trace only these cases with jax.profiler (repeatable; after --case)")
  args = ap.parse_args(argv)
  size = (dict(population=50, elites=5, iterations=2, hidden=(32, 32), horizon=10)
          if args.small else {})
  env = benchmarking.environment()

  def emit(part, case, fn):
    p = case.get("particles", 1 if case["propagation"] == "expectation" else
                 (5 if args.small else 20))
    full = {"problem": "walker2d", "particles": p, **size, **case}
    try:
      row = {"part": part, **fn(**full)}
    except Exception as e:  # noqa: BLE001 - a failing variant is a result, not a crash
      row = {"part": part, **full, "error": f"{type(e).__name__}: {str(e)[:400]}"}
    row["environment"] = env
    line = json.dumps(row)
    if args.out:
      with open(args.out, "a") as f:
        f.write(line + "\n")
    msg = row.get("error") or (f"{row.get('ms_per_action', row.get('wall_ms_per_call')):.3f} ms"
                               f"  compile {row.get('compile_s', 0):.1f} s"
                               f"  kernels {row.get('kernels_per_call', '-')}")
    if "gap_ms_per_call" in row:
      msg += f"  idle between kernels {row['gap_ms_per_call']:.3f} ms, before: " + ", ".join(
          f"{g['name'][:40]} {g['ms_per_call']:.3f} ms x{g['count_per_call']:g} "
          f"(max {g['max_us']:.0f} us)" for g in row["gaps_before"][:6])
    print(f"{part:7s} {case}: {msg}", file=sys.stderr, flush=True)

  if args.case or args.profile_case:
    for case in args.case:
      emit("sweep", case, lambda **c: benchmarking.planner_throughput(
          repeats=3 if args.small else 20, **c))
    for case in args.profile_case:
      emit("profile", case, benchmarking.profile_planner)
    return
  if not args.skip_sweep:
    for case in sweep_cases(args.small):
      emit("sweep", case, lambda **c: benchmarking.planner_throughput(
          repeats=3 if args.small else 20, **c))
  for case in profile_cases(args.small):
    emit("profile", case, benchmarking.profile_planner)


if __name__ == "__main__":
  main()
