"""Run by test_sharding.py in a subprocess with 4 simulated CPU devices (XLA_FLAGS)."""

import json
import sys

import jax
import numpy as np

from dats_jax.models import EnsembleConfig
from dats_jax.planning import PlannerConfig
from dats_jax.trainer import Experiment, TrainConfig, run
from dats_jax.transfer import transfer_matrix

assert jax.device_count() == 4, jax.devices()
cfg = TrainConfig(algo="dats", env="pendulum", delay=2, trials=2, seeds=4, episode_length=20,
                  ensemble=EnsembleConfig(hidden_sizes=(16,), weight_decays=(0.0, 0.0),
                                          epochs=2),
                  planner=PlannerConfig(horizon=5, population=12, elites=3, iterations=2,
                                        particles=5))
plain = run(Experiment(cfg))
exp = Experiment(cfg, devices=4)
sharded = run(exp)
leaf = jax.tree_util.tree_leaves(sharded.model)[0]
out = {
    "sharded_devices": len(leaf.sharding.device_set),
    "returns_equal": all(a["eval/returns"] == b["eval/returns"]
                         for a, b in zip(plain.history, sharded.history)),
    "params_equal": all(np.array_equal(a, b) for a, b in zip(
        jax.tree_util.tree_leaves(plain.model), jax.tree_util.tree_leaves(sharded.model))),
    # XLA picks the loop order of a reduction by the shard's shape, so sums over the data
    # (normaliser, losses) can differ in the last bit between 4 seeds on one device and
    # one seed on each of four: report the largest difference relative to the largest value.
    "params_max_rel_diff": max(
        float(np.max(np.abs(np.asarray(a, np.float64) - np.asarray(b, np.float64)))
              / max(float(np.max(np.abs(np.asarray(a, np.float64)))), 1e-30))
        for a, b in zip(jax.tree_util.tree_leaves(plain.model),
                        jax.tree_util.tree_leaves(sharded.model))
        if np.asarray(a).dtype.kind == "f"),
    "buffers_equal": bool(np.array_equal(plain.buffer.obs, sharded.buffer.obs)),
}
try:
  Experiment(TrainConfig(seeds=3), devices=4)
  out["indivisible_error"] = None
except ValueError as err:
  out["indivisible_error"] = str(err)
small = dict(cfg.__dict__)
small.update(seeds=2, trials=1)
t_plain = transfer_matrix(TrainConfig(**small), [1, 2], [1, 3])
t_shard = transfer_matrix(TrainConfig(**small), [1, 2], [1, 3], devices=4)
out["transfer_equal"] = t_plain["mean"] == t_shard["mean"]
json.dump(out, sys.stdout)
