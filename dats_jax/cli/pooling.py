"""Pooling runs that differ only in their seeds (``plot --pool-seeds``, ``table``)."""

from __future__ import annotations

import numpy as np

from dats_jax.cli.train import UsageError

POOLABLE = ("seed", "seeds")   # config fields in which pooled runs (`plot --pool-seeds`,
                               # `table`) may differ


def config_differences(a: dict, b: dict) -> list[str]:
  """The fields of two run configs that differ, leaving out :data:`POOLABLE`, sorted."""
  return sorted(k for k in set(a) | set(b) if k not in POOLABLE and a.get(k) != b.get(k))


def shared_seed(configs: list[dict]) -> int | None:
  """A base ``seed`` that two of the configs share (their seeds would count twice), or None."""
  seeds = [c["seed"] for c in configs]
  return next((x for x in seeds if seeds.count(x) > 1), None)


def pool_seeds(curves: list[tuple[str, dict, list[dict]]]) -> list[tuple[str, dict, list[dict]]]:
  """Curves with the same label merged into one: their seeds' returns side by side, trial by
  trial, over the trials every one of them has run (mean and std recomputed over the pooled
  seeds). Raises UsageError when two runs of a label differ in more than the seeds, or share a
  base seed (they would count the same seeds twice)."""
  groups: dict[str, list[tuple[dict, list[dict]]]] = {}
  for label, cfg, rows in curves:
    groups.setdefault(label, []).append((cfg, rows))
  pooled = []
  for label, members in groups.items():
    first, _ = members[0]
    for cfg, _ in members[1:]:
      differ = config_differences(first, cfg)
      if differ:
        raise UsageError(f"cannot pool the seeds of {label}: the runs differ in "
                         f"{', '.join(differ)}")
    shared = shared_seed([cfg for cfg, _ in members])
    if shared is not None:
      raise UsageError(f"cannot pool the seeds of {label}: two runs share --seed {shared}, "
                       "so their seeds would count twice")
    rows = []
    for trial in zip(*(r for _, r in members)):
      steps = {t["train/env_steps"] for t in trial}
      if len(steps) > 1:
        raise UsageError(f"cannot pool the seeds of {label}: trial {trial[0]['trial']} "
                         f"ends at different env steps {sorted(steps)}")
      returns = np.concatenate([t["eval/returns"] for t in trial]).astype(float)
      rows.append({"trial": trial[0]["trial"], "train/env_steps": steps.pop(),
                   "eval/returns": returns.tolist(), "eval/return_mean": float(returns.mean()),
                   "eval/return_std": float(returns.std()),
                   "eval/random": all(t.get("eval/random", False) for t in trial)})
    n = len(rows[0]["eval/returns"]) if rows else 0
    name = f"{label}, {n} seeds" if len(members) > 1 else label
    pooled.append((name, {**first, "seeds": n}, rows))
  return pooled
