"""The ``dats-jax`` command line: the only place that prints, parses flags or writes files.

    dats-jax train --algo dats --env pendulum --delay 4 [--seeds K] [--trials T] [--out DIR]
    dats-jax train --resume DIR [--trials T]
    dats-jax transfer --env pendulum --train-delays 1 2 4 8 --test-delays 1 2 4 8 16
    dats-jax table DIR [DIR ...] --out DIR      # transfer folders of other seeds, pooled
    dats-jax plot DIR [DIR ...] [--pool-seeds] [--reference LABEL=RETURN ...] [--out FILE]
    dats-jax stats DIR [DIR ...] [--pool-seeds] [--trials 41-50 ...] [--json FILE]
    dats-jax bench planner|model|profile|env [--small] [--out FILE]
    dats-jax envs
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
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
    shown = [f"--{option.replace('_', '-')} " + ("{" + ",".join(choices) + "}" if choices
                                                 else "N") + f" (default {default})"
             for option, (default, choices) in envs.option_info(name).items()]
    print(f"{name:18s} {kind}  {'  '.join(shown)}".rstrip())
  return 0


def _cmd_bench(args) -> int:
  from dats_jax import benchmarking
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
  elif args.which == "profile":
    import jax
    kw = dict(population=50, elites=5, iterations=2, hidden=(32, 32), horizon=10,
              particles=5) if args.small else dict(particles=20)
    cases = [dict(kernel="xla")]
    if jax.default_backend() == "gpu":
      cases.append(dict(kernel="fused", compute_dtype="bfloat16"))
    for case in cases:
      r = benchmarking.profile_planner(problem="walker2d", propagation="tsinf", **kw, **case)
      results.append(r)
      print(f"walker2d tsinf {case['kernel']:5s} {r['wall_ms_per_call']:9.3f} ms/plan, "
            f"{r['kernels_per_call']:.0f} kernels, busy {r['kernel_busy_ms_per_call']:.3f} ms",
            file=sys.stderr, flush=True)
  elif args.which == "env":
    gym, brax = {"contacts": "gymnasium"}, {"contacts": "brax"}
    cases = ([("pendulum-mbbl", 1, 50, {}), ("pendulum-mbbl", 10, 50, {})] if args.small else
             [("pendulum-mbbl", 10, 200, {}), ("cartpole", 10, 200, {}),
              ("walker2d-mbbl", 1, 1000, gym), ("walker2d-mbbl", 1, 1000, brax),
              ("walker2d-mbbl", 10, 1000, gym), ("walker2d-mbbl", 10, 1000, brax)])
    for env, num_envs, steps, options in cases:
      r = benchmarking.env_stepping(env, num_envs, steps, **options)
      results.append(r)
      contacts = f" {options['contacts']} contacts" if options else ""
      print(f"{env:14s} x{num_envs:<3d} {r['ms_per_step']:9.4f} ms/step "
            f"(compile {r['compile_s']:.1f} s){contacts}", file=sys.stderr, flush=True)
  else:
    kw = dict(hidden=(32, 32), data_size=1000, epochs=1, repeats=2) if args.small else {}
    for batch in (32, 256):
      r = benchmarking.model_training(batch_size=batch, **kw)
      results.append(r)
      print(f"batch {batch:4d}: {r['samples_per_s']:12.0f} samples/s "
            f"(compile {r['compile_s']:.1f} s)", file=sys.stderr, flush=True)
  text = benchmarking.write_record(args.which, args.out, results=results)
  if not args.out:
    print(text)
  return 0


def build_parser() -> argparse.ArgumentParser:
  from dats_jax.agents import ALGOS
  from dats_jax.agents import MODEL_FREE_ALGOS
  from dats_jax.cli import stats, train, transfer

  ap = _Parser(prog="dats-jax", description="Delay-aware model-based RL (DATS) in JAX.")
  ap.add_argument("--version", action="version", version=f"dats-jax {dats_jax.__version__}")
  sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
  p = sub.add_parser("train", help="run one algorithm on one task (writes a run folder)",
                     description="Trains and evaluates a model-based agent on a delayed task. "
                     "Writes config.json, metrics.jsonl, summary.csv, learning_curve.png, "
                     "checkpoint.msgpack, model.msgpack and environment.json (versions, device, "
                     "commit; one record per start) into --out.")
  p.add_argument("--algo", default="dats", choices=ALGOS + MODEL_FREE_ALGOS,
                 help="model-based variant or model-free baseline (default dats)")
  train.add_run_options(p)
  p.add_argument("--out", help="output folder (must be new or empty); default runs/...")
  p.add_argument("--resume", metavar="DIR", help="continue the interrupted run in DIR")
  p.set_defaults(func=train.cmd_train)
  p = sub.add_parser("transfer", help="Table 1: models trained at delay i planning at delay n",
                     description="Trains DATS at every train delay in one batched run "
                     "(OUT/train), retrains any baselines per test delay (OUT/baselines/), "
                     "then plans at every test delay. Writes transfer.json, transfer.csv and "
                     "transfer.png into --out; every run folder is checkpointed per trial.")
  train.add_run_options(p, with_delay=False)
  p.add_argument("--train-delays", type=int, nargs="+", default=None, metavar="I",
                 help="delays the models are trained at (default 1 2 4 8)")
  p.add_argument("--test-delays", type=int, nargs="+", default=None, metavar="N",
                 help="delays they plan at (default 1 2 4 8 16)")
  p.add_argument("--test-horizon", type=int, default=None, metavar="H",
                 help="planning horizon at the test delays (default: the training one; a "
                 "horizon that counts the pending steps must exceed the largest test delay)")
  p.add_argument("--baselines", nargs="*", default=None, choices=["rtac", "sac-aug"],
                 help="model-free baselines, retrained at every test delay")
  p.add_argument("--out", help="output folder (must be new or empty)")
  p.add_argument("--resume", metavar="DIR", help="continue the interrupted table in DIR")
  p.add_argument("--models", metavar="DIR",
                 help="no training: the finished table DIR's models plan at --test-delays "
                 "(default DIR's) with --test-horizon (default DIR's), written into a new --out")
  p.set_defaults(func=transfer.cmd_transfer)
  p = sub.add_parser("table", help="Table 1 of transfer folders that differ only in --seed, "
                     "pooled over all their seeds",
                     description="Reads transfer.json of each folder (written by `dats-jax "
                     "transfer` with the same options but another --seed) and writes the "
                     "pooled transfer.json, transfer.csv and transfer.png into --out.")
  p.add_argument("tables", nargs="+", metavar="DIR")
  p.add_argument("--out", required=True, help="output folder (must be new or empty)")
  p.set_defaults(func=transfer.cmd_table)
  p = sub.add_parser("plot", help="learning curves of one or more run folders on one axis",
                     description="Learning curves of run folders on one axis. Runs whose "
                     "legend labels would clash but whose settings differ (other than the "
                     "seeds) are labelled with the differing settings, e.g. horizon=23.")
  p.add_argument("runs", nargs="+", metavar="DIR")
  p.add_argument("--out", help="PNG path (default DIR/comparison.png of the first run)")
  p.add_argument("--title")
  p.add_argument("--pool-seeds", action="store_true",
                 help="merge the runs that differ only in --seed into one curve over all "
                 "their seeds")
  p.add_argument("--reference", type=_reference, action="append", metavar="LABEL=RETURN",
                 help="a dashed level to read the curves against, e.g. 'zero actions=188.4' "
                 "(repeatable)")
  p.set_defaults(func=train.cmd_plot)
  stats.add_parser(sub)
  p = sub.add_parser("envs", help="list the registered tasks")
  p.set_defaults(func=_cmd_envs)
  p = sub.add_parser("bench", help="time the planner, the model trainer or the tasks' "
                                    "stepping, or profile a plan (JSON out)")
  p.add_argument("which", choices=["planner", "model", "profile", "env"])
  p.add_argument("--small", action="store_true", help="CPU-sized problems")
  p.add_argument("--out", help="write the JSON to this file instead of stdout")
  p.set_defaults(func=_cmd_bench)
  return ap


def _reference(text: str) -> tuple[str, float]:
  """``LABEL=RETURN`` of ``plot --reference`` as (label, return)."""
  label, sep, value = text.rpartition("=")
  try:
    if not (sep and label.strip()):
      raise ValueError
    return label.strip(), float(value)
  except ValueError:
    raise argparse.ArgumentTypeError(
        f"expected LABEL=RETURN (e.g. 'zero actions=188.4'), got {text!r}") from None


def main(argv=None) -> int:
  parser = build_parser()
  args = parser.parse_args(argv)
  if not getattr(args, "func", None):
    parser.print_help()
    return 0
  _import_quietly()
  from dats_jax.cli.train import UsageError
  try:
    return args.func(args)
  except UsageError as err:
    print(f"dats-jax: error: {err}", file=sys.stderr)
    return 2
  except BrokenPipeError:  # e.g. `dats-jax envs | head`: the reader left; not an error
    os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
  except KeyboardInterrupt:
    print("dats-jax: interrupted; the last finished trial is checkpointed (use --resume)",
          file=sys.stderr)
    return 130


if __name__ == "__main__":
  sys.exit(main())
