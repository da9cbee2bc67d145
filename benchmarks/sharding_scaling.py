"""Wall time per trial with the seeds axis sharded over 1, 2, 4, ... devices.

    python benchmarks/sharding_scaling.py --devices 1 2 4 --seeds 8      # all visible devices
    XLA_FLAGS=--xla_force_host_platform_device_count=4 python benchmarks/sharding_scaling.py

Each configuration runs ``--trials`` planning trials after the random one; the first planning
trial (which compiles) is reported apart from the median of the others.
"""

import argparse
import json
import statistics
import sys
import time

import jax

from dats_jax import benchmarking
from dats_jax.models import EnsembleConfig
from dats_jax.planning import PlannerConfig
from dats_jax.trainer import Experiment, TrainConfig


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--devices", type=int, nargs="+", default=None)
  ap.add_argument("--seeds", type=int, default=8)
  ap.add_argument("--trials", type=int, default=3)
  ap.add_argument("--env", default="pendulum")
  ap.add_argument("--small", action="store_true", help="tiny model and planner (CPU)")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  counts = args.devices or sorted({1, jax.device_count()})
  if args.small:
    ens = EnsembleConfig(hidden_sizes=(32, 32), weight_decays=(0.0,) * 3, epochs=2)
    plan = PlannerConfig(horizon=10, population=50, elites=5, iterations=2, particles=5)
    extra = dict(episode_length=50)
  else:
    ens, plan, extra = EnsembleConfig(), PlannerConfig(horizon=50, particles=20,
                                                       propagation="tsinf"), {}
  results = []
  for n in counts:
    cfg = TrainConfig(env=args.env, delay=2, trials=args.trials, seeds=args.seeds,
                      ensemble=ens, planner=plan, **extra)
    exp = Experiment(cfg, devices=n if n > 1 else None)
    state = exp.init()
    times = []
    while state.trial <= cfg.trials:
      t = time.perf_counter()
      state, m = exp.run_trial(state)
      times.append(time.perf_counter() - t)
    r = {"devices": n, "seeds": args.seeds, "first_planning_trial_s": times[1],
         "trial_s_median": statistics.median(times[2:]) if len(times) > 2 else None,
         "final_return_mean": m["eval/return_mean"]}
    results.append(r)
    print(json.dumps(r), file=sys.stderr, flush=True)
  base = results[0]["trial_s_median"]
  for r in results:
    r["speedup"] = base / r["trial_s_median"] if base and r["trial_s_median"] else None
  print(benchmarking.write_record("sharding_scaling", args.out, small=args.small,
                                  env=args.env, results=results))


if __name__ == "__main__":
  main()
