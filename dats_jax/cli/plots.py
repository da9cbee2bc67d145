"""Matplotlib figures written by the CLI (headless: the Agg backend)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def learning_curves(runs: list[tuple[str, list[dict]]], path, title: str | None = None,
                    references: tuple[tuple[str, float], ...] = ()):
  """Return (mean +- std over seeds) against environment steps, one line per run; each
  (label, return) of ``references`` (say, what zero actions score) as a dashed level."""
  fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=120)
  for (label, level), color in zip(references, ("0.3", "0.55", "0.75", "0.15")):
    ax.axhline(level, color=color, ls="--", lw=1.0, label=f"{label} ({level:g})")
  for label, rows in runs:
    if not rows:
      continue
    x = np.array([r["train/env_steps"] for r in rows])
    m = np.array([r["eval/return_mean"] for r in rows])
    s = np.array([r["eval/return_std"] for r in rows])
    line, = ax.plot(x, m, marker="o", ms=3, label=label)
    ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2)
    if rows[0].get("eval/random"):  # the first trial acts uniformly at random
      ax.plot(x[:1], m[:1], marker="x", ms=8, ls="none", color=line.get_color())
  ax.set_xlabel("environment steps (x: the random-action trial)")
  ax.set_ylabel("trial return (mean ± std over seeds)")
  if title:
    ax.set_title(title)
  ax.grid(alpha=0.3)
  ax.legend(loc="lower right", fontsize=8)
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)


def transfer_heatmap(result: dict, path, title: str | None = None):
  """Rows: test delay n; columns: train delay i; cells: mean return."""
  mean = np.array(result["mean"])
  fig, ax = plt.subplots(figsize=(1.2 + 1.1 * mean.shape[1], 1.0 + 0.6 * mean.shape[0]),
                         dpi=120)
  im = ax.imshow(mean, cmap="viridis", aspect="auto")
  ax.set_xticks(range(mean.shape[1]), [str(i) for i in result["train_delays"]])
  ax.set_yticks(range(mean.shape[0]), [str(n) for n in result["test_delays"]])
  ax.set_xlabel("model trained at delay i")
  ax.set_ylabel("planning at delay n")
  for r in range(mean.shape[0]):
    for c in range(mean.shape[1]):
      ax.text(c, r, f"{mean[r, c]:.0f}", ha="center", va="center", color="w", fontsize=8)
  fig.colorbar(im, ax=ax, label="return")
  if title:
    ax.set_title(title, fontsize=9)
  fig.tight_layout()
  fig.savefig(path)
  plt.close(fig)
