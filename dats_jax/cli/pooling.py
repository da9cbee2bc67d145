"""Pooling runs that differ only in their seeds (``plot --pool-seeds``, ``table``)."""

from __future__ import annotations

import numpy as np

from dats_jax.cli.train import UsageError

POOLABLE = ("seed", "seeds")   # config fields in which pooled runs (`plot --pool-seeds`,
                               # `table`) may differ


def config_differences(a: dict, b: dict) -> list[str]:
  """The fields of two run configs that differ, leaving out :data:`POOLABLE`, sorted (values
  compared as config.json holds them)."""
  return sorted(k for k in set(a) | set(b)
                if k not in POOLABLE and _as_json(a.get(k)) != _as_json(b.get(k)))


def _as_json(v):
  """A config value as config.json holds it: tuples (a TrainConfig's) as lists, inside dicts
  too."""
  if isinstance(v, dict):
    return {k: _as_json(x) for k, x in v.items()}
  return [_as_json(x) for x in v] if isinstance(v, (list, tuple)) else v


def _flat(cfg: dict, prefix: str = "") -> dict:
  """A config's leaves under dotted names, as config.json holds them: {"planner.horizon": 23,
  "ensemble.hidden_sizes": [64, 64], ...} (a sweep's per-delay configs hold tuples)."""
  out = {}
  for k, v in cfg.items():
    if isinstance(v, dict):
      out.update(_flat(v, f"{prefix}{k}."))
    else:
      out[prefix + k] = _as_json(v)
  return out


def distinguish_labels(curves: list[tuple[str, dict, list[dict]]],
                       most: int = 3) -> list[tuple[str, dict, list[dict]]]:
  """Curves whose labels clash although their configs differ in more than the seeds get the
  differing settings appended, so that a legend tells them apart and :func:`pool_seeds` pools
  only runs that differ in their seeds: two 'dats (n=16)' runs planning 23 and 31 steps become
  'dats (n=16, horizon=23)' and 'dats (n=16, horizon=31)'. A setting is named by its last part
  unless two differing ones share it; past ``most`` settings the rest are counted. Curves of a
  label whose runs differ only in the seeds keep it."""
  groups: dict[str, list[dict]] = {}
  for label, cfg, _ in curves:
    groups.setdefault(label, []).append(_flat(cfg))
  differing = {}
  for label, flats in groups.items():
    keys = sorted({k for f in flats for k in f} - set(POOLABLE))
    differing[label] = [k for k in keys if len({repr(f.get(k)) for f in flats}) > 1]
  out = []
  for label, cfg, rows in curves:
    keys = differing[label]
    if keys:
      flat = _flat(cfg)
      leaves = [k.rsplit(".", 1)[-1] for k in keys]
      names = [leaf if leaves.count(leaf) == 1 else key for key, leaf in zip(keys, leaves)]
      parts = [f"{name}={flat.get(key)}" for name, key in zip(names, keys)][:most]
      if len(keys) > most:
        parts.append(f"+{len(keys) - most} more")
      label = (f"{label[:-1]}, {', '.join(parts)})" if label.endswith(")")
               else f"{label} ({', '.join(parts)})")
    out.append((label, cfg, rows))
  return out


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
