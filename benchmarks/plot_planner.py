"""Bar chart of measured planner times per variant, from the JSON the GPU scripts wrote.

    python benchmarks/plot_planner.py benchmarks/results/kernels_h200_4227d18/kernels.jsonl \\
        --peer benchmarks/results/tune_h100_5d64893/peer_mbrl_lib.json --out planner.png

One bar per (problem, propagation, kernel, dtype, tile) row of ``profile_planner.py`` JSON
lines, grouped by problem and propagation; failed cases are left out. ``--peer`` draws
mbrl-lib's ms per action for each walker2d propagation as a dashed line (its card is named in
the legend). A row's label says its device.
"""

import argparse
import json
import sys


def load_rows(paths):
  rows = []
  for path in paths:
    with open(path) as f:
      rows += [json.loads(line) for line in f if line.strip()]
  return [r for r in rows if "error" not in r and "ms_per_call" in r]


def label(r):
  tile = f" {r['block_rows']}x{r['num_warps']}" if r.get("kernel", "xla") != "xla" else ""
  unroll = f" unroll {r['unroll']}" if r.get("unroll", 1) > 1 else ""
  return f"{r['kernel']} {r['compute_dtype'].replace('bfloat16', 'bf16')}{tile}{unroll}"


def group(r):
  seeds = f", {r['seeds']} seeds" if r.get("seeds", 1) > 1 else ""
  return f"{r['problem']} {r['propagation']}{seeds}"


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("jsonl", nargs="+")
  ap.add_argument("--peer", help="peer_mbrl_lib.py JSON (walker2d sizes)")
  ap.add_argument("--out", required=True)
  args = ap.parse_args(argv)
  rows = load_rows(args.jsonl)
  if not rows:
    sys.exit("no successful rows in " + ", ".join(args.jsonl))
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  groups = sorted({group(r) for r in rows})
  fig, axes = plt.subplots(1, len(groups), figsize=(4.2 * len(groups), 4.2), squeeze=False)
  peer = {}
  if args.peer:
    with open(args.peer) as f:
      rec = json.load(f)
    peer = {row["propagation"]: row["mbrl_lib"]["ms_per_action"] for row in rec["results"]}
    peer_device = rec["environment"]["device"].split(":")[-1]
  for ax, g in zip(axes[0], groups):
    sel = sorted((r for r in rows if group(r) == g), key=lambda r: -r["ms_per_call"])
    ax.barh([label(r) for r in sel], [r["ms_per_call"] for r in sel], color="tab:blue")
    for i, r in enumerate(sel):
      ax.text(r["ms_per_call"], i, f" {r['ms_per_call']:.1f}", va="center", fontsize=8)
    prop = sel[0]["propagation"]
    if sel[0]["problem"] == "walker2d" and prop in peer:
      ax.axvline(peer[prop], color="tab:red", ls="--", label=f"mbrl-lib ({peer_device})")
      ax.legend(fontsize=8, loc="lower right")
    devices = sorted({r["environment"]["device"].split(":")[-1] for r in sel})
    ax.set_title(f"{g}\n{', '.join(devices)}", fontsize=9)
    ax.set_xlabel("ms per call (all seeds plan one action)")
    ax.tick_params(axis="y", labelsize=8)
  fig.tight_layout()
  fig.savefig(args.out, dpi=120)
  print(args.out)


if __name__ == "__main__":
  main()
