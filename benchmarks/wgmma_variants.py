"""The per-step Mosaic GPU kernel (``--planner-kernel wgmma``) in each of its variants, timed.

    python benchmarks/wgmma_variants.py --out variants.json                  # GPU, paper sizes
    python benchmarks/wgmma_variants.py --variant exact,serial,whole --variant tanh,overlap,pieces
    python benchmarks/wgmma_variants.py --variant tanh,overlap,whole,folded \
        --variant tanh,overlap,whole,product
    python benchmarks/wgmma_variants.py --small                              # CPU interpreter

``--variant SWISH,MMA,STORE[,BIASES]`` picks the swish form (exact | tanh | tanh-bf16),
whether a chunk's MMAs overlap the next chunk's wait (serial | overlap), how each layer's
activations are stored (whole | pieces: 64 columns at a time) and where the biases are
(folded: in the weight ring, the default | product: a bias product ahead of each layer);
default: the eight of exact and tanh, then tanh-bf16 with overlapping MMAs and either store,
all with folded biases. ``--slots`` gives the ring slots to time each with (default: the most
that fit; at 128 rows 4 for the pendulum's 6 outputs and 3 for walker2d's 34 with folded
biases, 3 and 2 without). Each variant runs one ensemble forward (bf16 operands, 128 rows per
instance unless ``--block-rows`` says 64 or both) on the walker2d TSinf rows (2,000 per
member, each member its own) and on the pendulum e2e rows (5,000 shared by every member: 10
seeds x 500 candidates with one particle), against the flax ensemble in float32 at "highest"
precision; it reports compile time apart from the median run time and the largest mean and
log-variance errors. With MOSAIC_GPU_DUMP_PTXAS=1 (and MOSAIC_GPU_DUMP_TO) the kernels' ptxas
reports come out in variant order, for benchmarks/ptxas_report.py.
"""

import argparse
import itertools
import sys

import jax
import numpy as np

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig, fused_wgmma

CHOICES = (("exact", "tanh", "tanh-bf16"), ("serial", "overlap"), ("whole", "pieces"),
           ("folded", "product"))
DEFAULT = ([v + ("folded",) for v in itertools.product(*CHOICES[:3]) if v[0] != "tanh-bf16"]
           + [("tanh-bf16", "overlap", "whole", "folded"),
              ("tanh-bf16", "overlap", "pieces", "folded")])
PROBLEMS = (("walker2d", 2000, False), ("pendulum", 5000, True))   # (problem, rows, shared)


def _variant(text: str) -> tuple[str, str, str, str]:
  parts = tuple(text.split(","))
  if len(parts) == len(CHOICES) - 1:
    parts += (CHOICES[-1][0],)
  if len(parts) != len(CHOICES) or any(p not in c for p, c in zip(parts, CHOICES)):
    raise SystemExit(f"--variant takes {','.join('|'.join(c) for c in CHOICES)}, got {text!r}")
  return parts


def run(variants, hidden, rows_scale: float, repeats: int, block_rows,
        slot_counts=(0,)) -> list[dict]:
  """One row per (problem, rows per instance, variant, ring slots; 0: the kernel's default,
  each count timed once, those that do not fit skipped): sizes, timing and errors (or the
  error message)."""
  out = []
  for problem, rows, shared in PROBLEMS:
    spec = benchmarking.PLANNER_PROBLEMS[problem]
    s, a = spec["obs_size"], spec["action_size"]
    rows = max(1, int(rows * rows_scale))
    model = DynamicsModel(EnsembleConfig(5, hidden, weight_decays=(0.0,) * (len(hidden) + 1)),
                          s, a)
    state = model.init(jax.random.key(0))
    params = model.elite_params(state)
    k = params["max_logvar"].shape[0]
    x = jax.random.normal(jax.random.key(1), ((rows,) if shared else (k, rows)) + (s + a,))
    with jax.default_matmul_precision("highest"):
      ref = [np.asarray(r) for r in jax.jit(model.apply)(
          params, state.normalizer, np.broadcast_to(x, (k,) + x.shape) if shared else x)]
    packs = {b: fused_wgmma.pack(params, state.normalizer, fold_biases=b == "folded")
             for b in CHOICES[-1]}
    for block, variant in itertools.product(block_rows, variants):
      swish, mma, store, biases = variant
      packed = packs[biases]
      most = fused_wgmma.ring_slots(packed, block)
      for slots in sorted({n or most for n in slot_counts if n <= most}, reverse=True):
        out.append(_case(problem, rows, shared, k, hidden, block, variant, slots, packed, x,
                         ref, repeats))
  return out


def _case(problem, rows, shared, k, hidden, block, variant, slots, packed, x, ref, repeats):
  """One timed kernel, checked against ``ref``: its row."""
  swish, mma, store, biases = variant
  row = {"problem": problem, "rows": rows, "shared": shared, "members": k,
         "hidden": list(hidden), "block_rows": block, "swish": swish, "mma": mma,
         "store": store, "biases": biases, "slots": slots}
  fn = lambda p, x: fused_wgmma.forward(  # noqa: E731
      p, x, block_rows=block, swish=swish, overlap=mma == "overlap",
      piecewise=store == "pieces", slots=slots)
  try:
    t = benchmarking.time_jitted(fn, packed, x, repeats=repeats)
    got = [np.asarray(g) for g in t.pop("output")]
    row.update(t, max_abs_err_mean=float(np.max(np.abs(got[0] - ref[0]))),
               max_abs_err_logvar=float(np.max(np.abs(got[1] - ref[1]))))
  except Exception as e:  # noqa: BLE001 - a failing variant is a result
    row["error"] = f"{type(e).__name__}: {str(e)[:600]}"
  return row


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="tiny sizes, for the CPU interpreter")
  ap.add_argument("--variant", action="append", default=[], type=_variant)
  ap.add_argument("--block-rows", type=int, nargs="+", choices=(64, 128),
                  help="rows per kernel instance (default 128; 64 with --small)")
  ap.add_argument("--slots", type=int, nargs="+", default=[0],
                  help="ring slots to time each variant with (0: the kernel's default, the "
                       "most that fit; counts that do not fit are skipped)")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  variants = args.variant or DEFAULT
  hidden, scale, repeats, block = (((32, 32), 0.02, 2, 64) if args.small
                                   else ((200, 200, 200, 200), 1.0, 20, 128))
  rows = run(variants, hidden, scale, repeats, args.block_rows or (block,), args.slots)
  for r in rows:
    print(f"{r['problem']} {r['rows']} rows, {r['block_rows']} a block, {r['slots']} slots, "
          f"{r['swish']} swish, {r['mma']} MMAs, {r['store']} stores, {r['biases']} biases: "
          + (r.get("error") or
          f"{r['run_ms_median']:.4f} ms (compile {r['compile_s']:.1f} s), max error mean "
          f"{r['max_abs_err_mean']:.2e}, logvar {r['max_abs_err_logvar']:.2e}"), file=sys.stderr)
  print(benchmarking.write_record("wgmma_variants", args.out, cases=rows))


if __name__ == "__main__":
  main()
