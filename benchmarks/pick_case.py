"""Which timed planner case a long run should use: the least compile + run time.

    python benchmarks/pick_case.py ROWS.jsonl --key unroll --calls 10000

ROWS.jsonl holds ``profile_planner.py --case`` rows (JSON lines). A row's cost for a run of
CALLS planner calls is ``compile_s + CALLS * ms_per_call / 1000`` seconds; rows with an error
or without both timings are passed over. Prints the best row's value of KEY alone on stdout
(for a shell variable) and one line per row with its cost on stderr; exit 1 (nothing on
stdout) when no row was timed.
"""

from __future__ import annotations

import argparse
import json
import sys


def timed_rows(path: str) -> list[dict]:
  """The error-free rows of ``path`` with both timings; [] if none (or no file)."""
  try:
    with open(path) as f:
      rows = [json.loads(line) for line in f if line.strip()]
  except (OSError, json.JSONDecodeError):
    return []
  return [r for r in rows if "error" not in r and "compile_s" in r and "ms_per_call" in r]


def cost_s(row: dict, calls: int) -> float:
  """Seconds of a run of ``calls`` planner calls with this row's program."""
  return float(row["compile_s"]) + calls * float(row["ms_per_call"]) / 1000.0


def pick(rows: list[dict], key: str, calls: int) -> dict | None:
  """The row of least :func:`cost_s` (the first of equals); None for no rows."""
  return min(rows, key=lambda r: cost_s(r, calls)) if rows else None


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("rows")
  ap.add_argument("--key", required=True, help="the case field to print, e.g. unroll")
  ap.add_argument("--calls", type=int, required=True, help="planner calls in the run")
  args = ap.parse_args(argv)
  if args.calls < 0:
    ap.error(f"--calls must be >= 0, got {args.calls}")
  rows = timed_rows(args.rows)
  for r in rows:
    print(f"pick_case: {args.key} {r.get(args.key)}: compile {float(r['compile_s']):.1f} s + "
          f"{args.calls} x {float(r['ms_per_call']):.3f} ms = {cost_s(r, args.calls):.1f} s",
          file=sys.stderr)
  best = pick(rows, args.key, args.calls)
  if best is None:
    print(f"pick_case: no timed row in {args.rows}", file=sys.stderr)
    return 1
  print(best.get(args.key))
  return 0


if __name__ == "__main__":
  sys.exit(main())
