"""Whether a planner timed under other XLA flags is faster: exit 0 if so, 1 if not (or unknown).

    python benchmarks/faster_flags.py BASE.jsonl OTHER.jsonl [--gain 0.05]

Each file holds ``profile_planner.py --case`` rows (JSON lines); the first row of each that
timed without an error is compared by ``ms_per_action``. Prints one line saying what it found,
so that a GPU call's log shows why a later piece ran with or without the flags.
"""

from __future__ import annotations

import argparse
import json
import sys


def first_timing(path: str) -> float | None:
  """ms per action of the first error-free row in ``path``; None if none (or no file)."""
  try:
    with open(path) as f:
      for line in f:
        row = json.loads(line)
        if "error" not in row and "ms_per_action" in row:
          return float(row["ms_per_action"])
  except (OSError, json.JSONDecodeError):
    return None
  return None


def verdict(base: float | None, other: float | None, gain: float) -> tuple[bool, str]:
  """(other is at least ``gain`` faster than base, the line to print)."""
  if base is None or other is None:
    return False, f"faster_flags: no timing to compare (base {base}, other {other})"
  faster = other <= (1.0 - gain) * base
  return faster, (f"faster_flags: {other:.3f} against {base:.3f} ms per action "
                  f"({other / base:.3f}x): {'faster' if faster else 'not'} by {gain:.0%} or more")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("base")
  ap.add_argument("other")
  ap.add_argument("--gain", type=float, default=0.05,
                  help="the fraction of base's time other must save (default 0.05)")
  args = ap.parse_args(argv)
  if not 0.0 <= args.gain < 1.0:
    ap.error(f"--gain must be in [0, 1), got {args.gain}")
  faster, line = verdict(first_timing(args.base), first_timing(args.other), args.gain)
  print(line)
  return 0 if faster else 1


if __name__ == "__main__":
  sys.exit(main())
