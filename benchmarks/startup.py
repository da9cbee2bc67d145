"""Where a `dats-jax train` run's time goes before its first learning trial is planned.

    python benchmarks/startup.py --out startup.json -- --env pendulum-mbbl --preset paper \
        --seeds 10 --delay 1 --planner-kernel wgmma --planner-dtype bfloat16

The options after ``--`` are `dats-jax train`'s. The stages, each timed on its own and in
the order the CLI runs them: importing dats_jax (with jax), starting the backend
(``jax.devices()``), building the experiment, ``init`` (its first compiles included), the
ensemble's training step and the planning rollout compiled one after the other (what
``compile_ahead`` overlaps), and trial 0 (random actions). Prints one line a stage and writes
them as JSON with the environment, so the e2e's seconds before trial 1 can be split.
"""

import argparse
import json
import sys
import time

T0 = time.perf_counter()


def main(argv=None):
  argv = sys.argv[1:] if argv is None else argv
  ours, train = (argv[:argv.index("--")], argv[argv.index("--") + 1:]) if "--" in argv else (
      argv, [])
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--out", help="the stages as JSON")
  args = ap.parse_args(ours)
  stages = {}

  def stage(name, fn):
    t = time.perf_counter()
    out = fn()
    stages[name] = time.perf_counter() - t
    print(f"startup: {name} {stages[name]:.2f} s", flush=True)
    return out

  def imports():
    import jax  # noqa: F401
    from dats_jax import benchmarking, trainer  # noqa: F401
    from dats_jax.cli import build_parser  # noqa: F401
  stage("import", imports)
  stages["import_since_start"] = time.perf_counter() - T0

  import jax

  from dats_jax import benchmarking
  from dats_jax.cli import build_parser
  from dats_jax.cli.train import default_delay, resolve_config
  from dats_jax.trainer import make_experiment
  stage("backend", jax.devices)
  parsed = build_parser().parse_args(["train", *train])
  config = resolve_config(parsed, parsed.algo, default_delay(parsed))
  exp = stage("make_experiment", lambda: make_experiment(config))
  state = stage("init", lambda: jax.block_until_ready(exp.init()))
  thunks = exp._ahead_thunks(state)
  for name, fn in thunks.items():
    stage(f"compile_{name}", fn)
  stage("trial0", lambda: exp.run_trial(state)[0])
  result = {"stages_s": stages, "argv": train, "config": config.to_dict(),
            "environment": benchmarking.environment()}
  if args.out:
    with open(args.out, "w") as f:
      json.dump(result, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
