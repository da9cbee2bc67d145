"""The paper's Table 1: DATS models trained at delay i, planning at delay n, in one batched run.

    result = transfer_matrix(TrainConfig(env="pendulum", seeds=3), [1, 2, 4, 8], [1, 2, 4, 8, 16])
    result["mean"][r][c]   # return planning at test_delays[r] with models trained at train_delays[c]

The pieces, for a caller that checkpoints the training (as ``dats-jax transfer`` does):
``transfer_config`` (the sweep to train), ``check_test_settings`` (what its models can plan
at), ``transfer_table`` (the evaluation), ``baseline_config`` (a model-free baseline at one
test delay) and ``baseline_rows`` (all baselines at all test delays, trained by a function the
caller gives).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from dats_jax.config import check_horizon_covers
from dats_jax.trainer import Experiment, TrainConfig, make_experiment, run


def transfer_config(config: TrainConfig, train_delays, test_delays,
                    test_horizon: int | None = None) -> TrainConfig:
  """The run that trains Table 1's models: a delay sweep, ``config.seeds`` runs at each train
  delay, with a pending buffer sized for the largest train or test delay. ``test_horizon``: the
  planning horizon at the test delays (default: the training one), checked to leave an
  optimised action at each."""
  if config.algo != "dats":
    raise ValueError("the transfer matrix is defined for dats (only it learns the bare plant)")
  train_delays, test_delays = list(train_delays), list(test_delays)
  if not train_delays:
    raise ValueError("give at least one train delay and one test delay")
  if min(train_delays) < 0:
    raise ValueError("delays must be >= 0")
  check_test_settings(config, test_delays, test_horizon)
  return dataclasses.replace(config, max_delay=max(train_delays + test_delays),
                             delay=train_delays[0], delays=tuple(train_delays))


def check_test_settings(config: TrainConfig, test_delays, test_horizon: int | None,
                        buffer: int | None = None) -> None:
  """Raises ValueError unless ``config``'s planner can plan at every one of ``test_delays``
  with ``test_horizon`` (None: the training one), leaving an optimised action at each, and
  (given ``buffer``, the pending buffer trained models were built with) within that buffer."""
  test_delays = list(test_delays)
  if not test_delays:
    raise ValueError("give at least one train delay and one test delay")
  if min(test_delays) < 0:
    raise ValueError("delays must be >= 0")
  if buffer is not None and max(test_delays) > buffer:
    raise ValueError(f"the models were trained with a pending buffer of {buffer} steps, so "
                     f"they cannot plan at delay {max(test_delays)}; train the table with "
                     "that test delay")
  if test_horizon is not None and (isinstance(test_horizon, bool) or test_horizon < 1):
    raise ValueError(f"test_horizon must be >= 1, got {test_horizon!r}")
  check_horizon_covers(planner_at_test(config.planner, test_horizon),
                       max(test_delays) + config.obs_delay)


def planner_at_test(planner, test_horizon: int | None):
  """The planner settings at the test delays: the training ones with ``test_horizon``."""
  if test_horizon is None:
    return planner
  return dataclasses.replace(planner, horizon=int(test_horizon))


def transfer_table(exp: Experiment, state, test_delays,
                   progress_fn: Callable[[str, dict], None] | None = None,
                   test_horizon: int | None = None,
                   devices: int | str | None = None) -> dict:
  """Plans at every test delay n with the trained sweep's models (no retraining, no data).

  ``test_horizon``: plan with this horizon instead of the training one (the models do not
  depend on it; with a horizon that counts the pending steps, a test delay above the training
  horizon needs a longer one); ``devices`` as the training run's.

  Returns {"train_delays", "test_delays", "test_horizon", "mean" [n][i], "std" [n][i],
  "returns" [n][i][k], "transitions_per_model"}: rows n, columns i, mean/std over the k
  seeds, and each seed's return (one episode each; a failed seed shows there, not only as a
  wide std).
  """
  planner = planner_at_test(exp.config.planner, test_horizon)
  if planner != exp.config.planner:
    exp = Experiment(dataclasses.replace(exp.config, planner=planner), devices=devices)
  train_delays, test_delays = list(exp.config.delays), list(test_delays)
  k = exp.config.seeds
  mean = np.zeros((len(test_delays), len(train_delays)))
  std = np.zeros_like(mean)
  per_seed = []
  for r, n in enumerate(test_delays):
    returns = exp.evaluate(state, n).reshape(len(train_delays), k)  # run j trains at [j // k]
    mean[r], std[r] = returns.mean(1), returns.std(1)
    per_seed.append(returns.tolist())
    if progress_fn:
      progress_fn("test", {"test_delay": n, "return_mean": mean[r].tolist()})
  return {"train_delays": train_delays, "test_delays": test_delays,
          "test_horizon": planner.horizon, "mean": mean.tolist(), "std": std.tolist(),
          "returns": per_seed,
          "transitions_per_model": (exp.config.trials + 1) * exp.T, "baselines": {}}


def baseline_config(config: TrainConfig, name: str, delay: int) -> TrainConfig | None:
  """A model-free baseline retrained at ``delay`` with the transfer run's settings, or None
  where it is not defined (e.g. RTAC at n = 0)."""
  try:
    return dataclasses.replace(config, algo=name, delay=delay, delays=None, max_delay=None)
  except ValueError:
    return None


def baseline_rows(config: TrainConfig, names, test_delays,
                  final_metrics: Callable[[str, int, TrainConfig], dict]) -> dict:
  """{name: {"mean": [n], "std": [n], "returns": [n][k]}} of model-free baselines retrained at
  every test delay (their last trial; "returns" per seed);
  ``final_metrics(name, n, config)`` trains one and returns its last trial's metrics. None
  where a baseline is undefined (e.g. RTAC at n = 0)."""
  out = {}
  for name in names:
    rows = out[name] = {"mean": [], "std": [], "returns": []}
    for n in test_delays:
      cfg_b = baseline_config(config, name, n)
      final = None if cfg_b is None else final_metrics(name, n, cfg_b)
      for field, metric in (("mean", "eval/return_mean"), ("std", "eval/return_std"),
                            ("returns", "eval/returns")):
        rows[field].append(None if final is None else final[metric])
  return out


def transfer_matrix(config: TrainConfig, train_delays, test_delays,
                    progress_fn: Callable[[str, dict], None] | None = None,
                    devices: int | str | None = None, baselines: tuple[str, ...] = (),
                    test_horizon: int | None = None) -> dict:
  """The paper's Table 1: models trained by DATS at delay i, planning at delay n.

  Every (train delay, seed) pair is one run of a single batched computation
  (:func:`transfer_config`, a delay sweep), so the whole grid trains at once and can be sharded
  over devices; testing at delay n reuses the trained models (:func:`transfer_table`).
  ``baselines`` are retrained at every test delay; ``test_horizon`` as in
  :func:`transfer_table` (the baselines do not plan). Returns the table with "baselines":
  {name: {"mean": [n], "std": [n], "returns": [n][k]}} (None where undefined).
  """
  exp = Experiment(transfer_config(config, train_delays, test_delays, test_horizon),
                   devices=devices)
  train_progress = (lambda _, m: progress_fn("train", m)) if progress_fn else None
  state = run(exp, progress_fn=train_progress)
  result = transfer_table(exp, state, test_delays, progress_fn, test_horizon, devices)

  def final_metrics(name, n, cfg_b):
    final = run(make_experiment(cfg_b, devices=devices)).history[-1]
    if progress_fn:
      progress_fn("baseline", {"algo": name, "test_delay": n,
                               "return_mean": final["eval/return_mean"]})
    return final

  result["baselines"] = baseline_rows(config, baselines, test_delays, final_metrics)
  return result


TABLE_KEYS = ("train_delays", "test_delays", "test_horizon", "transitions_per_model", "env",
              "preset")   # what the tables pooled by :func:`pool_tables` must share


def pool_tables(tables: list[dict]) -> dict:
  """Tables of :func:`transfer_matrix` (or ``dats-jax transfer``'s transfer.json) run with
  other seeds, as one table over all their seeds: each cell's per-seed returns side by side,
  its mean and std recomputed; the baselines' the same way (None where undefined).

  Raises ValueError when the tables differ in :data:`TABLE_KEYS` (a key that a table lacks,
  written before it was recorded, is not compared) or in their baselines, or lack per-seed
  returns. Which seeds the tables ran is the caller's to check (the tables do not say)."""
  if not tables:
    raise ValueError("give at least one table")
  first = tables[0]
  for t in tables:
    differ = [k for k in TABLE_KEYS if k in t and k in first and t[k] != first[k]]
    if differ:
      raise ValueError(f"the tables differ in {', '.join(differ)}")
    if sorted(t.get("baselines") or {}) != sorted(first.get("baselines") or {}):
      raise ValueError("the tables differ in their baselines")
    if "returns" not in t:
      raise ValueError("a table without per-seed returns cannot be pooled")

  def cell(runs):   # one cell's per-seed returns in each table (None: undefined there)
    if all(r is None for r in runs):
      return None, None, None
    if any(r is None for r in runs):
      raise ValueError("a cell is defined in some tables and not in others")
    returns = np.concatenate([np.asarray(r, float) for r in runs])
    return float(returns.mean()), float(returns.std()), returns.tolist()

  def rows(get):   # get(table, r) -> that table's row r: per cell, per-seed returns
    out = {"mean": [], "std": [], "returns": []}
    for r in range(len(first["test_delays"])):
      cells = [cell(list(col)) for col in zip(*(get(t, r) for t in tables))]
      for field, values in zip(("mean", "std", "returns"), zip(*cells)):
        out[field].append(list(values))
    return out

  pooled = {**{k: next((t[k] for t in tables if k in t), None) for k in TABLE_KEYS},
            **rows(lambda t, r: t["returns"][r]), "baselines": {}}
  pooled["seeds"] = len(pooled["returns"][0][0])
  for name in first.get("baselines") or {}:
    one = rows(lambda t, r: [t["baselines"][name]["returns"][r]])
    pooled["baselines"][name] = {f: [v[0] for v in one[f]] for f in one}
  return pooled
