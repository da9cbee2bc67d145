"""What do a task's episodes score without a planner? Zero and uniform random actions.

A learned agent's return means little until it is set beside what no control scores: on
``ant-mbbl`` the reward ``obs[13] - 3 (obs[0] - 0.57)^2 - 0.1 |a|^2 + 1`` pays 1 a step for
staying near the standing height, so an ant that does nothing already earns most of the 200 a
200-step episode can give without forward motion. For each baseline this plays ``--seeds``
episodes of ``--steps`` steps from the task's own reset distribution (keys split from
``--seed``; the same initial states for every baseline) and writes the returns and their split
into the state part (the reward the same states would earn at zero action) and the control part
(the rest, the action's cost), with the episode means of the observation dimensions ``--dims``.
With ``--runs`` it splits the same way the episodes that training runs' agents played in
``--trials`` (read back from each run's checkpoint buffer), so an agent can be set beside doing
nothing.

  python experiments/fixed_baselines.py --env ant-mbbl [--steps 200] [--seeds 10] [--dims 0 13]
      [--runs RUN_DIR ... [--trials 41 50]] [--out F.json]
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from dats_jax import envs, provenance

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from prefix_returns import load_full_trials  # noqa: E402  (sibling scripts)

BASELINES = ("zero", "random")


def episode_parts(env, steps: int, key: jax.Array, scale: jax.Array):
  """One episode of actions ``scale * U[-1, 1]^A`` (scale 0: zero actions).

  Returns (rewards [T], zero-action rewards [T], observations [T, S], alive [T]): the
  rewards, the ``reward_fn(obs, 0, next_obs)`` of the same transitions, the observations
  ``obs`` they start from, and 1 for the steps taken before the episode ended (a task's
  termination; the rewards after it are 0)."""
  k_reset, k_act = jax.random.split(key)
  acts = scale * jax.random.uniform(k_act, (steps, env.action_size), minval=-1.0, maxval=1.0)

  def step(carry, a):
    state, alive = carry
    nxt = env.step(state, a)
    free = env.reward_fn(state.obs, jnp.zeros_like(a), nxt.obs)
    out = (alive * nxt.reward, alive * free, state.obs, alive)
    return (nxt, alive * (1.0 - nxt.done)), out

  _, out = jax.lax.scan(step, (env.reset(k_reset), jnp.float32(1.0)), acts)
  return out


def check_dims(dims, size: int) -> None:
  """ValueError naming the ``dims`` outside an observation of ``size`` dimensions."""
  bad = [d for d in dims if not -size <= d < size]
  if bad:
    raise ValueError(f"--dims {bad} outside the {size} observation dimensions")


def summarize(r, free, obs, dims, alive=None) -> dict:
  """Per-episode split of rewards ``r`` [E, T] (zero-action rewards ``free`` [E, T], start
  observations ``obs`` [E, T, S], ``alive`` [E, T]: the steps taken, default all): returns,
  their mean and std over episodes, the mean state and control parts, the mean length, and
  each of ``dims``' mean over the steps taken."""
  r, free, obs = np.asarray(r, np.float64), np.asarray(free, np.float64), np.asarray(obs)
  alive = np.ones_like(r) if alive is None else np.asarray(alive, np.float64)
  check_dims(dims, obs.shape[-1])
  ret = r.sum(-1)
  return {"returns": ret.tolist(), "mean": float(ret.mean()), "std": float(ret.std()),
          "state_part_mean": float(free.sum(-1).mean()),
          "control_part_mean": float((r - free).sum(-1).mean()),
          "length_mean": float(alive.sum(-1).mean()),
          "obs_mean": {str(d): float((obs[..., d] * alive).sum() / alive.sum()) for d in dims}}


def baselines(env_name: str, steps: int, seeds: int, seed: int = 0, dims=()) -> dict:
  """The split returns of :data:`BASELINES` on ``env_name`` (one compiled program for both)."""
  if steps < 1 or seeds < 1:
    raise ValueError(f"steps and seeds must be positive, got {steps} and {seeds}")
  env = envs.make(env_name)
  check_dims(dims, env.observation_size)   # before the episodes are played, not after
  run = jax.jit(jax.vmap(lambda k, s: episode_parts(env, steps, k, s), in_axes=(0, None)))
  keys = jax.random.split(jax.random.key(seed), seeds)
  out = {}
  for name, scale in zip(BASELINES, (0.0, 1.0)):
    r, free, obs, alive = jax.device_get(run(keys, jnp.float32(scale)))
    out[name] = summarize(r, free, obs, dims, alive)
  return out


def run_parts(run_dir: pathlib.Path, trials=None, dims=()) -> dict:
  """The same split of the episodes a training run played in ``trials`` = (first, last)
  (inclusive; trial 0 is the random one; default: the last 10 it finished), all its seeds
  together."""
  cfg, exp, state = load_full_trials(run_dir)
  first, last = trials or (max(int(state.trial) - 10, 0), int(state.trial) - 1)
  if not 0 <= first <= last < state.trial:
    raise ValueError(f"{run_dir}: trials {first}..{last} outside the {state.trial} it finished")
  T, b = exp.T, state.buffer
  rows = slice(first * T, (last + 1) * T)
  obs, act, nxt = b.obs[:, rows], b.action[:, rows], b.next_obs[:, rows]
  r = exp.task.reward_fn(obs, act, nxt)
  free = exp.task.reward_fn(obs, jnp.zeros_like(act), nxt)
  eps = lambda x: np.asarray(x).reshape(-1, T, *x.shape[2:])  # noqa: E731  [runs * trials, T]
  return {"env": cfg.env, "steps": T, "trials": [first, last],
          **summarize(eps(r), eps(free), eps(obs), dims)}


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("--env", required=True, choices=envs.names())
  ap.add_argument("--steps", type=int, default=200)
  ap.add_argument("--seeds", type=int, default=10)
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--dims", type=int, nargs="*", default=[], help="observation dimensions")
  ap.add_argument("--runs", type=pathlib.Path, nargs="*", default=[], help="training run folders")
  ap.add_argument("--trials", type=int, nargs=2, default=None, metavar=("FIRST", "LAST"),
                  help="the runs' trials to split (default: the last 10 finished)")
  ap.add_argument("--out", type=pathlib.Path, help="JSON file")
  args = ap.parse_args(argv)
  t0 = time.perf_counter()
  try:   # the runs first: a run of another task is refused before the baselines are played
    runs = {str(d): run_parts(d, args.trials, args.dims) for d in args.runs}
    for name, r in runs.items():
      if (r["env"], r["steps"]) != (args.env, args.steps):
        raise SystemExit(f"{name} played {r['steps']}-step episodes of {r['env']}, not "
                         f"--steps {args.steps} of --env {args.env}")
    res = baselines(args.env, args.steps, args.seeds, args.seed, args.dims)
  except ValueError as e:
    raise SystemExit(str(e))
  for name, r in [*res.items(), *runs.items()]:
    print(f"{name}: {r['mean']:.1f} +- {r['std']:.1f} over {len(r['returns'])} episodes "
          f"of {r['length_mean']:.0f} steps on average "
          f"(state part {r['state_part_mean']:.1f}, control part {r['control_part_mean']:.1f}"
          + "".join(f", obs[{d}] {v:.3f}" for d, v in r["obs_mean"].items()) + ")")
  if args.out:
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"env": args.env, "steps": args.steps, "seeds": args.seeds,
                                    "seed": args.seed, "wall_s": time.perf_counter() - t0,
                                    "environment": provenance.environment(),
                                    **res, "runs": runs}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
