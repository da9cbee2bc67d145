"""Timeline of one kernel instance's warp groups from a whole-horizon kernel trace.

    python benchmarks/plot_kernel_trace.py TRACE.json[.gz] --groups 2 --out timeline.png
    python benchmarks/plot_kernel_trace.py TRACE.json.gz --groups 1 --steps 2 --first-step 4

Reads a Chrome trace that ``wgmma_rollout.rollout_sampled(..., trace_dir=...)`` wrote (the
``--trace-dir`` of ``benchmarks/wgmma_rollout_profile.py``; gzipped as the GPU scripts bring
them back) and draws, for the ``--instance``-th kernel instance (its ``--groups`` compute warp
groups and its copy warp group), each named region (chunk_wait, mma_wait, swish, slot_wait, ...)
as a bar on the SM clock, over ``--steps`` steps from ``--first-step`` (steps start at a compute
warp group's actions_wait; step 0 includes the kernel's prologue). Blank space is time outside
every region: MMA issue, address arithmetic, loads of the constants. It is the picture
behind the sums ``wgmma_rollout_profile.py`` prints: whether the two compute warp groups run in
step, and whether a chunk's wait or its MMAs hold the step.
"""

import argparse
import gzip
import json
import sys

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from wgmma_rollout_profile import regions  # noqa: E402

# One colour per region; regions not listed get the rest of the tab20 palette in turn.
COLOURS = {"chunk_wait": "tab:red", "mma_wait": "tab:blue", "mma_drain": "tab:cyan",
           "swish": "tab:green", "logvar": "tab:olive", "sample": "tab:purple",
           "noise_wait": "tab:pink", "actions_wait": "tab:orange", "states_out": "tab:brown",
           "states_out_wait": "tab:gray", "slot_wait": "salmon",
           "actions_free_wait": "tab:orange", "noise_free_wait": "tab:pink"}


def load(path: str) -> dict:
  opener = gzip.open if path.endswith(".gz") else open
  with opener(path, "rt") as f:
    return json.load(f)


def window(by_tid: dict, groups: int, instance: int, first_step: int, steps: int):
  """(rows, lo, hi): rows = [(label, [(name, begin, end), ...])] of the instance's warp groups,
  cycles relative to lo, the start of step ``first_step`` of its first compute warp group; hi
  is the start of step first_step + steps (or its last region's end)."""
  per = groups + 1
  tids = [t for t in sorted(by_tid) if (t - 1) // per == instance]
  if not tids:
    raise SystemExit(f"the trace has no instance {instance} at {groups} compute warp groups "
                     f"(tids {sorted(by_tid)[:8]}...)")
  compute = [t for t in tids if (t - 1) % per < groups]
  starts = [b for n, b, _ in by_tid[compute[0]] if n == "actions_wait"]
  if first_step >= len(starts):
    raise SystemExit(f"the trace holds {len(starts)} steps; --first-step {first_step} is past "
                     f"them")
  lo = starts[first_step] if first_step else by_tid[compute[0]][0][1]
  end = first_step + steps
  hi = starts[end] if end < len(starts) else max(e for t in tids for _, _, e in by_tid[t])
  rows = []
  for t in tids:
    role = (t - 1) % per
    label = f"compute {role}" if role < groups else "copy"
    rows.append((label, [(n, b - lo, e - lo) for n, b, e in by_tid[t] if e > lo and b < hi]))
  return rows, 0.0, hi - lo


def plot(rows, span: float, title: str, out: str):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  names = sorted({n for _, rs in rows for n, _, _ in rs})
  spare = iter(plt.get_cmap("tab20").colors)
  colour = {n: COLOURS.get(n) or next(spare) for n in names}
  fig, ax = plt.subplots(figsize=(15, 1.4 + 0.5 * max(len(rows), len(names) / 2)))
  for y, (_, rs) in enumerate(rows):
    for n, b, e in rs:
      ax.broken_barh([(max(b, 0), min(e, span) - max(b, 0))], (y - 0.4, 0.8),
                     facecolors=colour[n], edgecolor="none")
  ax.set_yticks(range(len(rows)), [label for label, _ in rows])
  ax.invert_yaxis()
  ax.set_xlim(0, span)
  ax.set_xlabel("SM clock cycles from the window's start (blank: outside every region)")
  ax.set_title(title)
  ax.legend(handles=[plt.Rectangle((0, 0), 1, 1, color=colour[n]) for n in names],
            labels=names, loc="center left", bbox_to_anchor=(1.01, 0.5), ncol=2, fontsize=8,
            frameon=False)
  fig.tight_layout()
  fig.savefig(out, dpi=120)
  plt.close(fig)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("trace")
  ap.add_argument("--groups", type=int, required=True,
                  help="compute warp groups an instance (1 at 64 rows, 2 at 128)")
  ap.add_argument("--instance", type=int, default=0)
  ap.add_argument("--first-step", type=int, default=1)
  ap.add_argument("--steps", type=int, default=1)
  ap.add_argument("--out", required=True)
  args = ap.parse_args(argv)
  rows, _, span = window(regions(load(args.trace)), args.groups, args.instance,
                         args.first_step, args.steps)
  plot(rows, span, f"{args.trace.rsplit('/', 1)[-1]}: instance {args.instance}, steps "
       f"{args.first_step}-{args.first_step + args.steps - 1}, {span:,.0f} cycles", args.out)
  print(f"wrote {args.out}: {len(rows)} warp groups, {span:,.0f} cycles")
  return 0


if __name__ == "__main__":
  sys.exit(main())
