"""Model training throughput: gradient steps and samples per second at the paper's sizes.

    python benchmarks/model_training.py             # 5 x 4 x 200, batch 32 and 256, 10k rows
    python benchmarks/model_training.py --small     # CPU-sized smoke benchmark
    python benchmarks/model_training.py --seeds 1 10 --batch 32   # the e2e's 10 vmapped seeds
"""

import argparse
import sys

from dats_jax import benchmarking


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU-sized problem")
  ap.add_argument("--data-size", type=int, default=10_000)
  ap.add_argument("--seeds", type=int, nargs="+", default=[1],
                  help="vmapped seeds trained at once, as the trainer does (e.g. 1 10)")
  ap.add_argument("--batch", type=int, nargs="+", default=[32, 256])
  ap.add_argument("--out", help="write the JSON here")
  args = ap.parse_args(argv)
  results = []
  for seeds in args.seeds:
    for batch in args.batch:
      kw = dict(hidden=(32, 32), data_size=1000, epochs=1, repeats=2) if args.small else dict(
          data_size=args.data_size)
      r = benchmarking.model_training(batch_size=batch, seeds=seeds, **kw)
      results.append(r)
      print(f"seeds {seeds:3d} batch {batch:4d}: {r['grad_steps_per_s']:10.1f} steps/s "
            f"{r['samples_per_s']:12.0f} samples/s  compile {r['compile_s']:.1f} s",
            file=sys.stderr, flush=True)
  print(benchmarking.write_record("model_training", args.out, results=results))


if __name__ == "__main__":
  main()
