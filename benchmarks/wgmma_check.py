"""The Mosaic GPU kernel (``--planner-kernel wgmma``) checked and timed beside the others.

    python benchmarks/wgmma_check.py --out wgmma_check.json          # paper sizes (GPU)
    python benchmarks/wgmma_check.py --small --out wgmma_check.json  # CPU: interpreter, tiny

Three parts: (1) the ensemble forward of each kernel (xla / fused-split / wgmma at 64 and 128 rows, bf16) against
float32 at "highest" precision, max abs error of mean and logvar, and its time alone for the
walker2d TSinf rows (500 x 20 / 5 per member) and the pendulum e2e rows (10 seeds x 500, every
member); (2) plan quality with wgmma against float32 plans (``benchmarking.precision_check``:
action difference and return gap next to CEM's own float32-vs-float32 spread).
"""

import argparse
import sys

import jax
import jax.numpy as jnp
import numpy as np

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig
from dats_jax.planning import make_model_propagator

KERNELS = (("xla", 128), ("fused-split", 128), ("wgmma", 64), ("wgmma", 128))   # (kernel, block_rows)


def forward_rows(problem: str, rows: int, shared: bool, hidden, repeats: int):
  spec = benchmarking.PLANNER_PROBLEMS[problem]
  s, a = spec["obs_size"], spec["action_size"]
  model = DynamicsModel(EnsembleConfig(5, hidden, weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  state = model.init(jax.random.key(0))
  k = model.config.elites
  x = jax.random.normal(jax.random.key(1), ((rows,) if shared else (k, rows)) + (s + a,))
  params = model.elite_params(state)
  with jax.default_matmul_precision("highest"):
    xb = x if not shared else jnp.broadcast_to(x, (k,) + x.shape)
    ref = [np.asarray(r) for r in jax.jit(model.apply)(params, state.normalizer, xb)]
  out = []
  for kernel, block_rows in KERNELS:
    prop = make_model_propagator(model, "expectation", "bfloat16", kernel=kernel,
                                 block_rows=block_rows)
    row = {"problem": problem, "rows": rows, "shared": shared, "kernel": kernel,
           "block_rows": block_rows, "compute_dtype": "bfloat16"}
    try:
      prepared = jax.jit(prop.prepare)(state)
      t = benchmarking.time_jitted(prop.forward, prepared, x, repeats=repeats)
      got = [np.asarray(g) for g in t.pop("output")]
      row.update(t, max_abs_err_mean=float(np.max(np.abs(got[0] - ref[0]))),
                 max_abs_err_logvar=float(np.max(np.abs(got[1] - ref[1]))),
                 ref_abs_max_mean=float(np.max(np.abs(ref[0]))))
    except Exception as e:  # noqa: BLE001 - a failing kernel is a result
      row["error"] = f"{type(e).__name__}: {str(e)[:600]}"
    print(row, file=sys.stderr, flush=True)
    out.append(row)
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--out")
  ap.add_argument("--skip-plans", action="store_true")
  args = ap.parse_args(argv)
  hidden = (32, 32) if args.small else (200, 200, 200, 200)
  repeats = 2 if args.small else 20
  forward = (forward_rows("walker2d", 40 if args.small else 2000, False, hidden, repeats)
             + forward_rows("pendulum", 70 if args.small else 5000, True, hidden, repeats))
  plans = []
  if not args.skip_plans:
    size = dict(population=16, elites=4, iterations=2, hidden=hidden) if args.small else {}
    for prop, p in (("tsinf", 20), ("expectation", 1)):
      try:
        c = benchmarking.precision_check(
            propagation=prop, particles=min(p, 5) if args.small else p,
            cases=2 if args.small else 8, kernel="wgmma", block_rows=64 if args.small else 128,
            **size)
      except Exception as e:  # noqa: BLE001
        c = {"propagation": prop, "error": f"{type(e).__name__}: {str(e)[:600]}"}
      print(c.get("error") or f"plans {prop}: action diff {c['max_action_diff']:.3f} (f32 vs "
            f"f32 {c['max_action_diff_float32_vs_float32']:.3f}), return gap "
            f"{c['mean_return_rel_gap']:.4f} (f32 vs f32 "
            f"{c['mean_return_rel_gap_float32_vs_float32']:.4f})", file=sys.stderr, flush=True)
      plans.append(c)
  print(benchmarking.write_record("wgmma_check", args.out, forward=forward, plans=plans))


if __name__ == "__main__":
  main()
