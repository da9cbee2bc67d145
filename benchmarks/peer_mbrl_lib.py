"""dats-jax's planner and mbrl-lib's PETS CEM agent, timed side by side in one process.

    python benchmarks/peer_mbrl_lib.py --out peer.json                    # the walker2d sizes
    python benchmarks/peer_mbrl_lib.py --ours xla,float32,1 fused,bfloat16,30
                                       # our planner as kernel,dtype,unroll (one or more)
    python benchmarks/peer_mbrl_lib.py --small                            # CPU smoke run

Both plan the same problem: a 5-member ensemble of 4 x 200 swish MLPs over S = 17, A = 6
(random weights: speed does not depend on them), N 500 candidates, 50 elites, 5 iterations,
alpha 0.1, P 20 particles, H 30, a quadratic reward. mbrl-lib (PyTorch, float32 matmuls as torch
defaults them, i.e. no TF32) has no delay prefix; ours includes the DATS prefix of n = 4 pending
actions, by default as a training run at delay 4 plans it (a 4-action buffer, ``min_delay`` 4: the
prefix in a fixed-length scan); ``--max-delay 16 --min-delay 0`` gives a 16-action buffer rolled
over a traced-length loop, as a run that may be asked for any delay up to 16. ``--plans-per-call
10`` times ours as a trial plans: weights prepared once, 10 plans in one device loop, the time
a plan a call's over 10 (mbrl-lib's agent plans from Python, one call a step, as in its own
loop). Each agent is warmed up (compile, CUDA context) before timing. Needs mbrl-lib 0.2
(``../shared/gpu/stage-wheels.sh --peer``); the JSON says which precision each figure used.
"""

import argparse
import os
import statistics
import sys
import time

os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # leave memory for torch

import numpy as np  # noqa: E402

from dats_jax import benchmarking  # noqa: E402
from dats_jax.planning import CHUNK_LAYOUTS  # noqa: E402

MBRL_PROPAGATION = {"ts1": "random_model", "tsinf": "fixed_model", "expectation": "expectation"}


def mbrl_lib_ms_per_action(propagation: str, particles: int, population: int, elites: int,
                           iterations: int, horizon: int, hidden: int, layers: int,
                           obs_size: int = 17, action_size: int = 6, repeats: int = 5) -> dict:
  import gymnasium as gym
  import mbrl.models
  import mbrl.planning
  import omegaconf
  import torch

  device = "cuda" if torch.cuda.is_available() else "cpu"
  net = mbrl.models.GaussianMLP(obs_size + action_size, obs_size, device, num_layers=layers,
                                ensemble_size=5, hid_size=hidden,
                                propagation_method=MBRL_PROPAGATION[propagation],
                                activation_fn_cfg={"_target_": "torch.nn.SiLU"})
  model = mbrl.models.OneDTransitionRewardModel(net, target_is_delta=True, normalize=True,
                                                learned_rewards=False)

  def reward_fn(action, next_obs):
    return (-(next_obs ** 2).sum(-1, keepdim=True)
            - 0.1 * (action ** 2).sum(-1, keepdim=True))

  def termination_fn(action, next_obs):
    return torch.zeros(next_obs.shape[0], 1, dtype=torch.bool, device=next_obs.device)

  class Spaces:  # ModelEnv reads only the spaces
    observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_size,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (action_size,), np.float32)

  model_env = mbrl.models.ModelEnv(Spaces(), model, termination_fn, reward_fn,
                                   generator=torch.Generator(device=device).manual_seed(0))
  cfg = omegaconf.OmegaConf.create({
      # hydra >= 1.1 instantiates nested configs first; the agent must get the optimizer's.
      "_target_": "mbrl.planning.TrajectoryOptimizerAgent", "_recursive_": False,
      "planning_horizon": horizon,
      "replan_freq": 1, "verbose": False, "action_lb": [-1.0] * action_size,
      "action_ub": [1.0] * action_size,
      "optimizer_cfg": {"_target_": "mbrl.planning.CEMOptimizer",
                        "num_iterations": iterations, "elite_ratio": elites / population,
                        "population_size": population, "alpha": 0.1, "device": device,
                        "lower_bound": "???", "upper_bound": "???",
                        "return_mean_elites": True, "clipped_normal": False}})
  agent = mbrl.planning.create_trajectory_optim_agent_for_model(model_env, cfg, particles)
  obs = np.random.default_rng(0).standard_normal(obs_size).astype(np.float32)
  agent.act(obs)   # warm-up
  times = []
  for _ in range(repeats):
    agent.reset()
    if device == "cuda":
      torch.cuda.synchronize()
    t = time.perf_counter()
    agent.act(obs)
    if device == "cuda":
      torch.cuda.synchronize()
    times.append(1e3 * (time.perf_counter() - t))
  return {"library": "mbrl-lib", "version": _version("mbrl"), "torch": torch.__version__,
          "device": torch.cuda.get_device_name() if device == "cuda" else "cpu",
          "precision": "float32 (torch.backends.cuda.matmul.allow_tf32="
                       f"{torch.backends.cuda.matmul.allow_tf32})",
          "propagation": propagation, "particles": particles, "delay_prefix": 0,
          "ms_per_action": statistics.median(times), "ms_min": min(times)}


def _version(pkg):
  from importlib import metadata
  try:
    return metadata.version(pkg)
  except metadata.PackageNotFoundError:
    return None


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU-sized problem")
  ap.add_argument("--ours", nargs="*", default=["xla,float32,1"],
                  help="our planner settings to time, each kernel,compute_dtype,unroll"
                       "[,block_rows,num_warps[,activations[,chunks]]] (activations: "
                       "wgmma-rollout's smem or registers; chunks: its whole, halves, "
                       "staggered or pipelined, as --planner-chunks)")
  ap.add_argument("--max-delay", type=int, default=4, help="actions the prefix's buffer holds")
  ap.add_argument("--min-delay", type=int, default=4,
                  help="the prefix's steps in a fixed-length scan (the rest: a traced loop)")
  ap.add_argument("--plans-per-call", type=int, default=1, metavar="M",
                  help="ours plans M actions a call in one device loop from weights prepared "
                       "once, as a trial's step loop plans (ms per action: a call's over M); "
                       "1: one plan a call, packing included")
  ap.add_argument("--propagations", nargs="*", default=["ts1", "tsinf", "expectation"])
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  size = (dict(population=50, elites=5, iterations=2, horizon=10, hidden=32, layers=2)
          if args.small else
          dict(population=500, elites=50, iterations=5, horizon=30, hidden=200, layers=4))
  rows = []
  for prop in args.propagations:
    p = 1 if prop == "expectation" else (5 if args.small else 20)
    try:
      peer = mbrl_lib_ms_per_action(prop, p, repeats=2 if args.small else 5, **size)
    except Exception as e:  # noqa: BLE001 - report ours even if the peer cannot run
      peer = {"library": "mbrl-lib", "error": f"{type(e).__name__}: {str(e)[:400]}"}
    print(f"{prop:11s} mbrl-lib {peer.get('ms_per_action', float('nan')):9.2f} ms "
          f"{peer.get('error', '')}", file=sys.stderr, flush=True)
    for spec in args.ours:
      kernel, dtype, unroll, *tile = spec.split(",")
      tile = {name: cast(v) for (name, cast), v in zip(
          (("block_rows", int), ("num_warps", int), ("activations", str), ("chunks", str)),
          tile)}
      if "chunks" in tile:
        tile.update(CHUNK_LAYOUTS[tile.pop("chunks")])
      try:
        ours = benchmarking.planner_throughput(
            problem="walker2d", propagation=prop, particles=p, population=size["population"],
            elites=size["elites"], iterations=size["iterations"], horizon=size["horizon"],
            hidden=(size["hidden"],) * size["layers"], delay=4, max_delay=args.max_delay,
            min_delay=args.min_delay, compute_dtype=dtype,
            kernel=kernel, unroll=int(unroll), repeats=3 if args.small else 20,
            plans_per_call=args.plans_per_call, prepared=args.plans_per_call > 1, **tile)
      except Exception as e:  # noqa: BLE001 - a failing variant is a result; time the rest
        ours = {"spec": spec, "error": f"{type(e).__name__}: {str(e)[:600]}"}
      both = "ms_per_action" in peer and "ms_per_action" in ours
      row = {"propagation": prop, "particles": p, "mbrl_lib": peer, "dats_jax": ours,
             "speedup": peer["ms_per_action"] / ours["ms_per_action"] if both else None}
      rows.append(row)
      print(f"{'':11s} dats-jax {ours.get('ms_per_action', float('nan')):9.3f} ms ({spec})  "
            f"x{row['speedup'] or float('nan'):.0f} {ours.get('error', '')}",
            file=sys.stderr, flush=True)
  print(benchmarking.write_record("peer_mbrl_lib", args.out, size=size, results=rows))


if __name__ == "__main__":
  main()
