"""The ``dats-jax`` command line: the only place that prints, parses flags or writes files.

    dats-jax --version
    dats-jax envs                       # list the tasks
    dats-jax bench planner|model [--small] [--out FILE]
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import sys

import dats_jax


def _import_quietly():
  """Imports brax/MJX with their import-time prints (e.g. 'Failed to import warp') muted."""
  with contextlib.redirect_stdout(io.StringIO()):
    import dats_jax.delay  # noqa: F401  (pulls in brax and mujoco.mjx)


class _Parser(argparse.ArgumentParser):
  """argparse that exits with code 2 and one line on stderr (no usage dump) on bad input."""

  def error(self, message):
    self.exit(2, f"dats-jax: error: {message}\n")


def _cmd_envs(args) -> int:
  from dats_jax import envs
  for name in envs.names():
    kind = "mjx" if name in envs.MJX_TASKS else "jax"
    print(f"{name:18s} {kind}")
  return 0


def _cmd_bench(args) -> int:
  from dats_jax import benchmarking
  env = benchmarking.environment()
  results = []
  if args.which == "planner":
    kw = dict(population=50, elites=5, iterations=2, hidden=(32, 32), horizon=10,
              repeats=3) if args.small else {}
    for problem in ("pendulum", "walker2d"):
      for prop, p in (("ts1", 5 if args.small else 20), ("expectation", 1)):
        r = benchmarking.planner_throughput(problem=problem, propagation=prop, particles=p,
                                            **kw)
        results.append(r)
        print(f"{problem:9s} {prop:11s} P={p:<3d} {r['ms_per_action']:9.3f} ms/action "
              f"(compile {r['compile_s']:.1f} s)", file=sys.stderr, flush=True)
  else:
    kw = dict(hidden=(32, 32), data_size=1000, epochs=1, repeats=2) if args.small else {}
    for batch in (32, 256):
      r = benchmarking.model_training(batch_size=batch, **kw)
      results.append(r)
      print(f"batch {batch:4d}: {r['samples_per_s']:12.0f} samples/s "
            f"(compile {r['compile_s']:.1f} s)", file=sys.stderr, flush=True)
  text = json.dumps({"benchmark": args.which, "environment": env, "results": results},
                    indent=2)
  if args.out:
    with open(args.out, "w") as f:
      f.write(text + "\n")
  else:
    print(text)
  return 0


def build_parser() -> argparse.ArgumentParser:
  ap = _Parser(prog="dats-jax", description="Delay-aware model-based RL (DATS) in JAX.")
  ap.add_argument("--version", action="version", version=f"dats-jax {dats_jax.__version__}")
  sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
  p = sub.add_parser("envs", help="list the registered tasks")
  p.set_defaults(func=_cmd_envs)
  p = sub.add_parser("bench", help="time the planner or the model trainer (JSON out)")
  p.add_argument("which", choices=["planner", "model"])
  p.add_argument("--small", action="store_true", help="CPU-sized problems")
  p.add_argument("--out", help="write the JSON to this file instead of stdout")
  p.set_defaults(func=_cmd_bench)
  return ap


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  if not getattr(args, "func", None):
    parser.print_help()
    return 0
  _import_quietly()
  return args.func(args)


if __name__ == "__main__":
  sys.exit(main())
