"""Where the whole-horizon kernel's time goes, region by region, from its own clock (GPU only).

    python benchmarks/wgmma_rollout_profile.py --out profile.json --trace-dir traces/
    python benchmarks/wgmma_rollout_profile.py --case 128,3,2 --case 64,3,30 --case 128,2,16
    python benchmarks/wgmma_rollout_profile.py --case 128,3,2,exact --case 128,3,2,tanh-bf16
    python benchmarks/wgmma_rollout_profile.py --case 128,5,4,tanh,halves
    python benchmarks/wgmma_rollout_profile.py --fp8 --case 128,2,8,tanh,staggered

Each ``--case BLOCK,SLOTS,STEPS[,SWISH[,CHUNKS]]`` (CHUNKS: full, halves for
``half_chunks``, staggered for ``half_chunks`` and ``stagger``, pipelined for stagger "across") rolls walker2d-sized rows (5 members x 2,000 rows, 4 x 200
hidden units, bf16) through STEPS steps of ``wgmma_rollout.rollout_sampled`` with
``trace_dir``: every warp group records the SM clock at the entry and exit of the kernel's
named regions (Mosaic GPU's profiler, into the shared memory the kernel leaves spare, which
bounds STEPS: 2 at 128 rows with 3 slots, 16 with 2, 30 or more at 64 rows). The trace is read
back and summed per role (compute warp groups, the copy warp group) and region: cycles and
share of the warp group's span, the cycles outside every region (MMA issue, address
arithmetic, the swish of the heads), each step's cycles, and for each of a step's C chunks
how long the compute warp groups waited for its weights (chunk_wait) and for its MMAs
(mma_wait, mma_drain). The kernel is also timed without the trace, so the figures can be
read against the untraced kernel. Writes JSON with device, versions and commit; the raw
traces stay in ``--trace-dir``. With ``--fp8`` the cases run the fp8 kernel
(``fp8_rollout.rollout_sampled``, the noise drawn in the kernel; CHUNKS full: ``stagger=False``,
staggered: its default column blocks), whose regions are the same names; its SWISH may carry
``+carry`` (``carry_state``), ``+early`` (``early_draws``), ``+paired``
(``paired_draws``), ``+live`` (``live_hidden=200``, the walker2d model's units) and
``+narrowsample`` (``narrow_sample``), and ``--fp8-layout planner``
packs it as the planner does (32 state columns, 224 hidden units).
"""

import argparse
import collections
import glob
import json
import os
import statistics
import sys
import tempfile

import jax

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig, fp8_rollout, hashed_noise, wgmma_rollout
from dats_jax.planning import CHUNK_LAYOUTS


# the first of each: the default (tanh-bf16: the bf16 kernel's only; tanh-f16, poly-f16,
# half-poly, and linear and zero, ablations that time what the swish costs: the fp8 kernel's
# only)
SWISH = ("tanh", "exact", "tanh-bf16", "tanh-f16", "poly-f16", "half-poly", "linear", "zero")
CHUNKS = ("full", "halves", "staggered", "pipelined")


FP8_OPTIONS = {"carry": ("carry_state", True), "early": ("early_draws", True),  # SWISH+carry
               "paired": ("paired_draws", True), "live": ("live_hidden", 200),  # (--fp8)
               "narrowsample": ("narrow_sample", True)}


def _case(text: str) -> tuple[int, int, int, str, str]:
  parts = text.split(",")
  usage = (f"BLOCK,SLOTS,STEPS[,{'|'.join(SWISH)}[+{'+'.join(FP8_OPTIONS)}]"
           f"[,{'|'.join(CHUNKS)}]]")
  swish = parts[3].split("+") if len(parts) > 3 else []
  if (len(parts) not in (3, 4, 5) or not all(p.isdigit() for p in parts[:3])
      or any(v not in c for v, c in zip([*swish[:1], *parts[4:]], (SWISH, CHUNKS)))
      or any(o not in FP8_OPTIONS for o in swish[1:])):
    raise SystemExit(f"--case takes {usage}, got {text!r}")
  named = parts[3:] + [c[0] for c in (SWISH, CHUNKS)[len(parts) - 3:]]
  return (*(int(p) for p in parts[:3]), *named)


def regions(trace: dict) -> dict[int, list[tuple[str, float, float]]]:
  """{tid: [(name, begin, end), ...]} in clock cycles from the trace's B/E events, in order."""
  out, open_ = collections.defaultdict(list), {}
  for e in trace["traceEvents"]:
    key = (e["tid"], e["name"])
    if e["ph"] == "B":
      open_[key] = e["ts"] * 1e3
    elif key in open_:
      out[e["tid"]].append((e["name"], open_.pop(key), e["ts"] * 1e3))
  return dict(out)


def summarise(by_tid: dict, groups: int, chunks: int) -> dict:
  """Per role (compute, copy): each region's cycles summed over that role's warp groups and its
  share of their spans, the cycles outside regions, each step's cycles (between a compute warp
  group's actions_wait entries) and the per-chunk waits of a step (chunk index = order of
  chunk_wait within the step)."""
  per = groups + 1
  roles = {"compute": [], "copy": []}
  for tid, rs in by_tid.items():
    roles["copy" if (tid - 1) % per == groups else "compute"].append(rs)
  out = {}
  for role, lists in roles.items():
    if not lists:
      continue
    spans = [rs[-1][2] - rs[0][1] for rs in lists]
    total = collections.Counter()
    count = collections.Counter()
    for rs in lists:
      for name, b, e in rs:
        total[name] += e - b
        count[name] += 1
    span = sum(spans)
    out[role] = {
        "warp_groups": len(lists), "mean_span_cycles": span / len(lists),
        "regions": {n: {"count_per_warp_group": count[n] / len(lists),
                        "cycles_per_warp_group": total[n] / len(lists),
                        "share": total[n] / span} for n in sorted(total, key=total.get,
                                                                  reverse=True)},
        "outside_regions_share": 1 - sum(total.values()) / span}
    if role != "compute":
      continue
    steps, waits = [], collections.defaultdict(lambda: collections.defaultdict(list))
    for rs in lists:
      starts = [b for n, b, _ in rs if n == "actions_wait"]
      steps += [b - a for a, b in zip(starts, starts[1:])]
      step, j = -1, 0
      for name, b, e in rs:
        if name == "actions_wait":
          step, j = step + 1, 0
        elif name == "chunk_wait":
          waits[j]["chunk_wait"].append(e - b)
          j += 1
        elif name in ("mma_wait", "mma_drain") and j:
          waits[j - 1][name].append(e - b)
    first = min(lists, key=lambda rs: rs[0][1])
    starts = [b for n, b, _ in first if n == "actions_wait"]
    if len(starts) > 1:   # the second step of the earliest compute warp group, from its start
      lo, hi = starts[1], starts[2] if len(starts) > 2 else float("inf")
      out[role]["timeline_step_1"] = [(n, round(b - lo), round(e - b)) for n, b, e in first
                                      if lo <= b < hi]
    out[role]["step_cycles"] = {"median": statistics.median(steps), "min": min(steps),
                                "max": max(steps), "n": len(steps)} if steps else None
    out[role]["per_chunk"] = [
        {"chunk": j, **{n: statistics.mean(v) for n, v in waits[j].items()}}
        for j in sorted(waits) if j < chunks]
  return out


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--case", action="append", default=[],
                  help="BLOCK,SLOTS,STEPS[,SWISH[,CHUNKS]] (repeatable; default 128,3,2 "
                  "64,3,30 128,2,16 128,3,2,tanh-bf16 128,5,4,tanh,halves "
                  "128,5,4,tanh,staggered)")
  ap.add_argument("--rows", type=int, default=2000, help="rows per member")
  ap.add_argument("--fp8", action="store_true", help="profile the fp8 kernel (CHUNKS full or "
                  "staggered; SWISH tanh, exact, tanh-f16, or the ablations linear and zero)")
  ap.add_argument("--fp8-layout", choices=("wide", "planner"), default="wide",
                  help="the fp8 kernel's packing: wide (64 state columns, 256 hidden units) or "
                  "the planner's (32 state columns, the narrow layout: 224)")
  ap.add_argument("--trace-dir", help="where the raw traces go (default: a temporary folder)")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  if jax.default_backend() != "gpu":
    raise SystemExit("the kernel trace needs a GPU (Mosaic GPU's profiler runs on the card)")
  cases = [_case(c) for c in (args.case or ["128,3,2", "64,3,30", "128,2,16",
                                            "128,3,2,tanh-bf16", "128,5,4,tanh,halves",
                                            "128,5,4,tanh,staggered"])]
  k, s, a, hidden, r = 5, 17, 6, (200, 200, 200, 200), args.rows
  model = DynamicsModel(EnsembleConfig(k, hidden, weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  state = model.init(jax.random.key(0))
  if args.fp8:
    bad = [c for c in cases if c[3].split("+")[0] not in fp8_rollout.SWISH_FP8_KERNEL
           or c[4] not in ("full", "staggered")]
    if bad:
      raise SystemExit(f"--fp8 cases take SWISH {' or '.join(fp8_rollout.SWISH_FP8_KERNEL)} and "
                       f"CHUNKS full or staggered; got {bad}")
    layout = ({} if args.fp8_layout == "wide" else
              {"state_columns": 32, "hidden_multiple": fp8_rollout.NARROW})
    packed = fp8_rollout.pack(model.elite_params(state), state.normalizer, s,
                              model.absolute_targets, **layout)
  elif any("+" in c[3] for c in cases):
    raise SystemExit(f"only --fp8 cases take +{'+'.join(FP8_OPTIONS)}")
  else:
    packed = wgmma_rollout.pack_rollout(model.elite_params(state), state.normalizer, s,
                                        model.absolute_targets)
  chunks = packed.ring.shape[1]
  root = args.trace_dir or tempfile.mkdtemp(prefix="wgmma_trace_")
  rows = []
  result = {"benchmark": "wgmma_rollout_profile", "environment": benchmarking.environment(),
            "kernel": "wgmma-rollout", "dtype": "float8_e4m3fn" if args.fp8 else "bfloat16",
            "problem": "walker2d (S 17, A 6, 5 x 4 x 200)", "cases": rows,
            **({"fp8_layout": args.fp8_layout} if args.fp8 else {}),
            "trace_dir": root}
  for case in cases:
    try:
      row = _profile_case(packed, case, root, k, r, s, a, chunks)
    except Exception as e:  # noqa: BLE001 - a failing case is a result; the others still run
      row = dict(zip(("block_rows", "slots", "steps", "swish", "chunks"), case),
                 error=f"{type(e).__name__}: {e}"[:2000])
      print(f"case {case}: failed: {row['error']}", flush=True)
    rows.append(row)
    if args.out:                       # after every case: a call cut short keeps what ran
      with open(args.out, "w") as f:
        json.dump(result, f, indent=1)
  return result


def _profile_case(packed, case, root, k, r, s, a, chunks) -> dict:
  """One case's row: the untraced kernel's time, then the trace's summary (printed too).

  A trace that fails (the profiler's own errors, no trace file) leaves the row with the
  untraced time and ``trace_error``.
  """
  block, slots, steps, swish, width = case
  keys = jax.random.split(jax.random.key(steps), 3)
  x0 = jax.random.normal(keys[0], (k, r, s))
  acts = jax.random.uniform(keys[1], (k, steps, r, a), minval=-1, maxval=1)
  fp8 = isinstance(packed, fp8_rollout.Fp8Packed)
  if fp8:                              # its noise from seed words, in the kernel
    eps = hashed_noise.noise_seeds(keys[2], k)
    name, *options = swish.split("+")
    kw = dict(block_rows=block, slots=slots, swish=name, stagger=width == "staggered",
              **dict(FP8_OPTIONS[o] for o in options))
    roll = fp8_rollout.rollout_sampled
  else:
    eps = jax.random.normal(keys[2], (k, steps, r, s))
    kw = dict(block_rows=block, slots=slots, swish=swish,
              **CHUNK_LAYOUTS["whole" if width == "full" else width])
    roll = wgmma_rollout.rollout_sampled
  plain = benchmarking.time_jitted(jax.jit(lambda x, u, e: roll(packed, x, u, e, **kw)),
                                   x0, acts, eps)
  plain.pop("output")
  row = {"block_rows": block, "slots": slots, "steps": steps, "swish": swish, "chunks": width,
         "rows_per_member": r, "instances": k * -(-r // block), "chunks_per_step": chunks,
         "untraced_ms": plain["run_ms_median"], "compile_s": plain["compile_s"]}
  print(f"rows {block}, slots {slots}, {steps} steps, swish {swish}, {width} chunks: "
        f"untraced {plain['run_ms_median']:.3f} ms", flush=True)
  folder = os.path.join(root, f"rows{block}_slots{slots}_steps{steps}_{swish}_{width}")
  os.makedirs(folder, exist_ok=True)
  try:
    traced = jax.jit(lambda x, u, e: roll(packed, x, u, e, trace_dir=folder, **kw))
    for _ in range(3):                 # the last call's trace is read (the first compiles)
      jax.block_until_ready(traced(x0, acts, eps))
    jax.effects_barrier()
    files = sorted(glob.glob(os.path.join(folder, "*trace.json")), key=os.path.getmtime)
    if not files:
      raise RuntimeError(f"no *trace.json in {folder} (it holds {os.listdir(folder)})")
    with open(files[-1]) as f:
      summary = summarise(regions(json.load(f)), block // 64,
                          chunks * (1 if width == "full" or fp8 else 2))
  except Exception as e:  # noqa: BLE001 - the untraced time stands; say why the trace did not
    row["trace_error"] = f"{type(e).__name__}: {e}"[:2000]
    print(f"  trace failed: {row['trace_error']}", flush=True)
    return row
  row.update(trace_file=os.path.relpath(files[-1], root), **summary)
  comp = summary["compute"]
  print(f"  compute span {comp['mean_span_cycles']:.0f} cycles, step median "
        f"{(comp['step_cycles'] or {}).get('median', float('nan')):.0f}", flush=True)
  for role in ("compute", "copy"):
    for n, v in summary.get(role, {}).get("regions", {}).items():
      print(f"  {role:7s} {n:18s} {v['count_per_warp_group']:6.1f} x "
            f"{v['cycles_per_warp_group'] / max(v['count_per_warp_group'], 1):8.0f} cycles = "
            f"{100 * v['share']:5.1f}%")
    if role in summary:
      print(f"  {role:7s} outside regions {100 * summary[role]['outside_regions_share']:5.1f}%")
  for c in comp["per_chunk"]:
    print("   chunk", c["chunk"], {n: round(v) for n, v in c.items() if n != "chunk"})
  return row

if __name__ == "__main__":
  sys.exit(0 if main() else 1)
