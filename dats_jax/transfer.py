"""The paper's Table 1: DATS models trained at delay i, planning at delay n, in one batched run.

    result = transfer_matrix(TrainConfig(env="pendulum", seeds=3), [1, 2, 4, 8], [1, 2, 4, 8, 16])
    result["mean"][r][c]   # return planning at test_delays[r] with models trained at train_delays[c]
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import numpy as np

from dats_jax.trainer import Experiment, TrainConfig, make_experiment, run


def transfer_matrix(config: TrainConfig, train_delays, test_delays,
                    progress_fn: Callable[[str, dict], None] | None = None,
                    devices: int | str | None = None, baselines: tuple[str, ...] = ()) -> dict:
  """The paper's Table 1: models trained by DATS at delay i, planning at delay n.

  Every (train delay, seed) pair is one run of a single batched computation (the delay is a
  per-run traced value), so the whole grid trains at once and can be sharded over devices;
  all delays share one ``max_delay`` and one compiled program. Testing at delay n reuses the
  trained models without retraining. Returns {"train_delays", "test_delays", "mean" [n][i],
  "std" [n][i], "transitions_per_model"} (rows n, columns i; mean/std over seeds).
  """
  if config.algo != "dats":
    raise ValueError("the transfer matrix is defined for dats (only it learns the bare plant)")
  train_delays, test_delays = list(train_delays), list(test_delays)
  k = config.seeds
  # Run r trains at train_delays[r // k]: a delay sweep (TrainConfig.delays).
  base = dataclasses.replace(config, max_delay=max(train_delays + test_delays),
                             delay=train_delays[0], delays=tuple(train_delays))
  exp = Experiment(base, devices=devices)
  state = exp.init()
  while state.trial <= base.trials:
    state, m = exp.run_trial(state)
    if progress_fn:
      progress_fn("train", m)
  mean = np.zeros((len(test_delays), len(train_delays)))
  std = np.zeros_like(mean)
  for r, n in enumerate(test_delays):
    returns = exp.evaluate(state, n).reshape(len(train_delays), k)
    mean[r], std[r] = returns.mean(1), returns.std(1)
    if progress_fn:
      progress_fn("test", {"test_delay": n, "return_mean": mean[r].tolist()})
  result = {"train_delays": train_delays, "test_delays": test_delays,
            "mean": mean.tolist(), "std": std.tolist(),
            "transitions_per_model": (base.trials + 1) * exp.T, "baselines": {}}
  for name in baselines:
    rows = {"mean": [], "std": []}
    for n in test_delays:
      try:
        cfg_b = dataclasses.replace(config, algo=name, delay=n, max_delay=None)
      except ValueError:
        rows["mean"].append(None)
        rows["std"].append(None)
        continue
      final = run(make_experiment(cfg_b, devices=devices)).history[-1]
      rows["mean"].append(final["eval/return_mean"])
      rows["std"].append(final["eval/return_std"])
      if progress_fn:
        progress_fn("baseline", {"algo": name, "test_delay": n,
                                 "return_mean": final["eval/return_mean"]})
    result["baselines"][name] = rows
  return result
