"""The whole-horizon Mosaic GPU kernel (``--planner-kernel wgmma-rollout``) on the card.

    python benchmarks/wgmma_rollout_check.py --out check.json          # walker2d sizes (GPU)
    python benchmarks/wgmma_rollout_check.py --small --out check.json  # CPU interpreter
    python benchmarks/wgmma_rollout_check.py --case 64,4,1000 --case 128,2,2000  # block,slots,rows
    python benchmarks/wgmma_rollout_check.py --case 128,0,2000,smem,exact,serial   # the earlier kernel
    python benchmarks/wgmma_rollout_check.py --case 128,0,2000,smem,tanh,overlap,smem,pieces
    python benchmarks/wgmma_rollout_check.py --case 128,0,2000,smem,tanh,overlap,registers,whole,halves

Rolls K members' rows through H steps of TSinf with the kernel (by default: 128 rows per
instance with the default ring and with 2 slots at 2,000 rows per member, and 64 rows at 1,000)
and with a float32 step loop of the flax ensemble on the same bf16-rounded noise; reports the largest state error per step
count and the kernel's time alone (compile apart). ``--case BLOCK,SLOTS,ROWS[,ACTIVATIONS]``
picks rows per instance, ring slots (0: the default), rows per member and where the
activations stay between layers (smem, the default, or registers); two more fields pick the
swish form (tanh, the default, exact, or tanh-bf16: on packed bf16 pairs) and whether a
chunk's MMAs overlap the next chunk's
wait (overlap, the default, or serial); two more where each step's state waits during the MLP
(registers, the default, or smem: read again from shared memory) and how the activations are
stored (whole, the default, or pieces: 64 columns at a time), and one more whether the ring
streams whole 64-row chunks (full, the default) or each as two of half the columns (halves:
twice the slots; staggered: also each layer's left half's swish during its right half's last
MMAs; pipelined: and its right half's during the next layer's first MMAs), and one more how
the states' shared-memory buffer is laid out (swizzled, the default: 16-column tiles in the
64-byte swizzle; rowmajor: the layout before 2026-12-24). With ``--rounds N`` the cases are
timed in turn, N rounds (``benchmarking.time_interleaved``), so that options a few percent
apart are ranked within one drift of the card. ROWS sets how many instances run
(K * ROWS / BLOCK), which tells a latency-bound ring (time per chunk falls with more slots)
from contended L2 (time per chunk falls with fewer instances).
"""

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig, fp8_rollout, wgmma_rollout
from dats_jax.models.dynamics import Normalizer
from dats_jax.planning import CHUNK_LAYOUTS


CHOICES = (("smem", "registers"), ("tanh", "exact", "tanh-bf16"), ("overlap", "serial"),
           ("registers", "smem"), ("whole", "pieces"),
           ("full", "halves", "staggered", "pipelined"),    # first: a case's default (the
           ("swizzled", "rowmajor"))  # kernel's own default chunk layout is staggered at these
# sizes since 2026-12-21)
USAGE = "BLOCK,SLOTS,ROWS[," + "[,".join("|".join(c) for c in CHOICES) + "]" * len(CHOICES)


def _case(text: str) -> tuple:
  """"BLOCK,SLOTS,ROWS[,ACTIVATIONS[,SWISH[,MMA[,STATE[,STORE[,CHUNKS[,STATES]]]]]]]" -> the
  tuple, defaults filled in."""
  parts = text.split(",")
  if not 3 <= len(parts) <= 3 + len(CHOICES):
    raise SystemExit(f"--case takes {USAGE}, got {text!r}")
  named = parts[3:] + [c[0] for c in CHOICES[len(parts) - 3:]]
  if any(v not in c for v, c in zip(named, CHOICES)):
    raise SystemExit(f"--case {text!r}: takes {USAGE}")
  return (*(int(v) for v in parts[:3]), *named)


PLAN_CHUNKS = {"default": {}, **CHUNK_LAYOUTS}


def _plans(width: str, small: bool, trained=None) -> dict:
  """The kernel's plans against full-float32 plans (``benchmarking.precision_check``) with chunk
  layout ``width`` ("LAYOUT", optionally followed by a swish form and "draws=kernel", e.g.
  "default,tanh-bf16" or "default,draws=kernel"): the first actions' largest difference and the mean return gap, each beside the same between two float32 plans
  from different keys (CEM's own spread). ``trained``: a ``benchmarking.trained_model`` to plan
  with (its task's reward and start states) instead of a fresh model."""
  layout, *more = width.split(",")
  options = dict(PLAN_CHUNKS.get(layout, {}))
  for m in more:
    if m in CHOICES[1] or m in fp8_rollout.SWISH_FP8:   # the fp8 kernel's own with ",fp8"
      options["swish"] = m
    elif m in ("draws=kernel", "draws=xla", "draws=kernel-early"):
      options["draws"] = m.split("=")[1]
    elif m in ("hidden_multiple=16", "hidden_multiple=64"):
      options["hidden_multiple"] = int(m.split("=")[1])
    elif m == "fp8":                      # the fp8 kernel (fp8_rollout; whole chunks)
      options["compute_dtype"] = "float8_e4m3fn"
    else:
      layout = None
  if layout not in PLAN_CHUNKS:
    raise SystemExit(f"--plans takes LAYOUT[,SWISH][,draws=kernel|xla|kernel-early][,hidden_multiple=16|64][,fp8]"
                     f" with LAYOUT one of "
                     f"{', '.join(PLAN_CHUNKS)} and SWISH one of {', '.join(CHOICES[1])} (with "
                     f"fp8: {', '.join(fp8_rollout.SWISH_FP8)}), "
                     f"got {width!r}")
  if jax.default_backend() != "gpu":   # the interpreter stalls inside the enclosing jit here
    row = {"chunks": width, "skipped": "plans need a GPU: in the CPU interpreter the kernel's "
           "warp groups wait on each other inside precision_check's jit"}
    print(f"plans ({width} chunks): {row['skipped']}", file=sys.stderr, flush=True)
    return row
  size = (dict(problem="pendulum", particles=5, cases=2, population=16, elites=4, iterations=2,
               hidden=(40, 40), block_rows=64) if small else
          dict(particles=20, cases=8, block_rows=128))
  try:
    compute = options.pop("compute_dtype", "bfloat16")
    row = benchmarking.precision_check(propagation="tsinf", kernel="wgmma-rollout",
                                       compute_dtype=compute, trained=trained, **size,
                                       **options)
  except Exception as e:  # noqa: BLE001 - a failing layout is a result
    row = {"error": f"{type(e).__name__}: {str(e)[:600]}"}
  row = {"chunks": width, **row}
  print(row.get("error") or
        f"plans ({width} chunks): first-action difference {row['max_action_diff']:.3f} "
        f"(float32 vs float32 {row['max_action_diff_float32_vs_float32']:.3f}), return gap "
        f"{row['mean_return_rel_gap']:.4f} (float32 vs float32 "
        f"{row['mean_return_rel_gap_float32_vs_float32']:.4f})"
        + (f", absolute {row['mean_return_abs_gap']:.3f} (float32 vs float32 "
           f"{row['mean_return_abs_gap_float32_vs_float32']:.3f}, mean |return| "
           f"{row['mean_abs_return']:.3f})" if "mean_return_abs_gap" in row else ""),
        file=sys.stderr, flush=True)
  return row


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--out")
  ap.add_argument("--case", action="append", default=[],
                  help=f"{USAGE} (repeatable; SLOTS 0 = the most that fit)")
  ap.add_argument("--plans", nargs="*", metavar="CHUNKS", default=None,
                  help="also plan with the kernel against full-float32 plans "
                       "(benchmarking.precision_check: TSinf, P 20, 8 random states at walker2d "
                       "sizes), once per chunk layout given (default, whole, halves, staggered, "
                       "pipelined; none given: default), each optionally with a swish form "
                       "where the noise is drawn and the hidden padding after commas "
                       "(default,tanh-bf16; default,draws=kernel; whole,hidden_multiple=16; "
                       "whole,fp8: the fp8 kernel)")
  ap.add_argument("--plans-trained", metavar="TASK",
                  help="--plans with a model trained on TASK's random-action transitions "
                       "(walker2d-mbbl; benchmarking.trained_model) instead of a fresh one, "
                       "whose predictions are too small for its precision to matter")
  ap.add_argument("--rounds", type=int, default=0,
                  help="time the cases in turn over this many rounds of 20 calls "
                       "(0: each alone, 20 calls)")
  args = ap.parse_args(argv)
  if args.small:
    k, s, a, hidden, h, r, cases = 2, 3, 1, (40, 40), 4, 70, ["64,0,70"]
  else:
    k, s, a, hidden, h, r, cases = 5, 17, 6, (200, 200, 200, 200), 30, 2000, [
        "128,0,2000", "128,2,2000", "64,0,1000"]
  cases = [_case(c) for c in (args.case or cases)]
  r = max(c[2] for c in cases)
  model = DynamicsModel(EnsembleConfig(k, hidden, weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  state = model.init(jax.random.key(0))
  keys = jax.random.split(jax.random.key(1), 5)
  norm = Normalizer(jax.random.normal(keys[0], (s + a,)),
                    jnp.exp(0.3 * jax.random.normal(keys[1], (s + a,))))
  params = model.elite_params(state)
  x0 = jax.random.normal(keys[2], (k, r, s))
  acts = jax.random.uniform(keys[3], (k, h, r, a), minval=-1, maxval=1)
  eps = jax.random.normal(keys[4], (k, h, r, s)).astype(jnp.bfloat16).astype(jnp.float32)

  @jax.jit
  def reference(x0):
    def step(x, inp):
      act, e = inp
      mean, logvar = model.apply(params, norm, model.inputs(x, act))
      nxt = model.from_targets(x, mean + jnp.exp(0.5 * logvar) * e)
      return nxt, nxt
    _, traj = jax.lax.scan(step, x0, (jnp.swapaxes(acts, 0, 1), jnp.swapaxes(eps, 0, 1)))
    return jnp.swapaxes(traj, 0, 1)                                  # [K, H, R, S]

  with jax.default_matmul_precision("highest"):
    ref = reference(x0)
  packed = wgmma_rollout.pack_rollout(params, norm, s, model.absolute_targets)
  env = benchmarking.environment()
  out = {"benchmark": "wgmma_rollout_check", "environment": env,
         "size": {"members": k, "states": s, "actions": a, "hidden": hidden, "horizon": h,
                  "rows_per_member": r}, "cases": []}
  chunks = packed.ring.shape[1]
  timed = []                          # (row, fn) of the cases to time in turn
  for block, slots, rows, where, swish, overlap, state_in, store, width, states in cases:
    opts = dict(block_rows=block, slots=slots or None, activations=where, swish=swish,
                overlap=overlap == "overlap", state_in=state_in, piecewise=store == "pieces",
                swizzled_states=states == "swizzled",
                **CHUNK_LAYOUTS["whole" if width == "full" else width])
    fn = lambda p, x, rows=rows, opts=opts: wgmma_rollout.rollout_sampled(  # noqa: E731
        p, x[:, :rows], acts[:, :, :rows], eps[:, :, :rows], **opts)
    instances = k * -(-rows // block)
    variant = {"block_rows": block, "slots": slots or "default", "rows_per_member": rows,
               "activations": where, "swish": swish, "mma": overlap, "state": state_in,
               "store": store, "chunks": width, "states_buffer": states}
    try:
      if args.rounds:                 # once here for the errors; timed in turn below
        t0 = time.perf_counter()
        got = jax.block_until_ready(jax.jit(fn)(packed, x0))
        res = {"first_call_s": time.perf_counter() - t0}
      else:
        res = benchmarking.time_jitted(fn, packed, x0, repeats=3 if args.small else 20)
        got = res.pop("output")
      err = jnp.abs(got - ref[:, :, :rows]).max(axis=(0, 2, 3))      # [H]
      row = {**variant, "instances": instances, **res,
             "max_abs_err_by_step": [float(e) for e in err],
             "ref_abs_max": float(jnp.abs(ref).max()),
             **_per_step(res, h, chunks)}
    except Exception as e:  # noqa: BLE001 - a failing variant is a result
      row = {**variant, "error": f"{type(e).__name__}: {str(e)[:600]}"}
    out["cases"].append(row)
    if args.rounds and "error" not in row:
      timed.append((row, fn))
      continue
    _report(row, h, rows, instances)
  if timed:
    results = benchmarking.time_interleaved([(fn, (packed, x0)) for _, fn in timed],
                                            rounds=args.rounds,
                                            repeats=3 if args.small else 20)
    for (row, _), res in zip(timed, results):
      res.pop("output")
      row.update(res, **_per_step(res, h, chunks), rounds=args.rounds)
      _report(row, h, row["rows_per_member"], row["instances"])
  if args.plans is not None:
    trained = None
    if args.plans_trained:
      trained = benchmarking.trained_model(
          args.plans_trained, **(dict(transitions=2000, envs=20, epochs=2, hidden=(40, 40))
                                 if args.small else {}))
      out["plans_model"] = {"task": args.plans_trained,
                            "heldout_rel_mse": trained.heldout_rel_mse}
    out["plans"] = [_plans(width, args.small, trained) for width in args.plans or ["default"]]
  if args.out:
    with open(args.out, "w") as f:
      json.dump(out, f, indent=1)


def _per_step(res: dict, h: int, chunks: int) -> dict:
  if "run_ms_median" not in res:
    return {}
  return {"ms_per_model_step": res["run_ms_median"] / h,
          "us_per_chunk": 1e3 * res["run_ms_median"] / (h * chunks)}


def _report(row: dict, h: int, rows: int, instances: int) -> None:
  msg = row.get("error") or (f"{row['run_ms_median']:.3f} ms for {h} steps "
                             f"({row['us_per_chunk']:.2f} us a weight chunk), compile "
                             f"{row['compile_s']:.1f} s, max error step 1 / {h}: "
                             f"{row['max_abs_err_by_step'][0]:.2e} / "
                             f"{row['max_abs_err_by_step'][-1]:.2e} (states up to "
                             f"{row['ref_abs_max']:.1f})")
  print(f"wgmma-rollout {row['block_rows']} rows, {row['slots']} slots, activations in "
        f"{row['activations']}, {row['swish']} swish, {row['mma']} MMAs, state in "
        f"{row['state']}, {row['store']} stores, {row['chunks']} chunks, states buffer "
        f"{row['states_buffer']}, {rows} rows per member ({instances} instances): {msg}",
        file=sys.stderr, flush=True)


if __name__ == "__main__":
  main()
