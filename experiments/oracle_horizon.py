"""The DATS planner with the task's true dynamics: what each delay and horizon allows at best.

    python experiments/oracle_horizon.py --env pendulum-mbbl --delays 1 4 8 16 \
        --horizons 50 --out experiments/results/oracle_pendulum-mbbl/paper_horizon.json
    python experiments/oracle_horizon.py --env pendulum-mbbl --delays 16 \
        --horizons 25 40 50 60 66 --out experiments/results/oracle_pendulum-mbbl/n16_horizons.json
    python experiments/oracle_horizon.py --env walker2d-mbbl --delays 1 --horizons 15 \
        --population 100 --iterations 3 --episodes 1 --steps 400 --falls

The MJX tasks whose observation holds the state (``walker2d-mbbl``, ``ant-mbbl``, halfcheetah;
with their default converged solver) plan with the plant itself, rebuilt from each predicted
observation (``MJXTask.true_dynamics``). On a CPU, ``--model native`` predicts with the same
model on MuJoCo's C engine instead (``dats_jax.envs.native``: about 14 ms for 500 walker2d rows
on 2 cores, against seconds with MJX there), while the episodes still step the MJX task. On
walker2d-mbbl the two engines agree to 1.4e-4 over 200 steps, falls included; on ant-mbbl they
part (MJX's float32; see that module).

No model is learned: the planner (CEM as in the paper's preset: 500/50/5, alpha 0.1, E) rolls
the true dynamics through the pending actions, so a shortfall here is the planner's or the
control problem's, not the model's. Horizons count the pending steps (the paper's convention),
so horizon H at delay n optimises H - n actions. One JSON row per (delay, horizon): mean, std,
min, max and the count of episodes below 0 over ``--episodes`` random starts, and each
episode's return and per-step rewards (``--obs-out`` keeps the observations reached, [episodes,
T, S] per row, in an .npz); with ``--falls`` also the step each episode falls (the
first step whose ``--window``-step mean reward is below ``--fallen``, -1 if none; as
``prefix_returns.py --falls``). Each episode runs ``--chunk`` steps per jitted call under a
progress bar (the numbers of one call, to float rounding), and ``--out`` / ``--obs-out`` are
rewritten after each row, so an interrupted run keeps the rows it finished. With ``--out``,
the row in progress is also saved after each chunk (``OUT.partial.npz``: the episodes' state
and steps so far); ``--resume`` with the same settings skips the rows in ``--out`` and
continues the saved row from its last chunk, with the numbers of an uninterrupted run.
"""

import argparse
import json
import os
import sys
import time

import jax
import numpy as np
from tqdm import tqdm

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from replan_horizon import first_below  # noqa: E402  (sibling script)

from dats_jax import envs  # noqa: E402
from dats_jax.planning import PlannerConfig, make_true_model_episodes  # noqa: E402


def default_chunk(steps: int, most: int = 10) -> int:
  """The largest divisor of ``steps`` up to ``most``: steps per jitted call."""
  return max(d for d in range(1, min(most, steps) + 1) if steps % d == 0)


def episode_rewards(task, delay: int, horizon: int, episodes: int, seed: int,
                    population: int, iterations: int = 5, steps: int | None = None,
                    chunk: int | None = None, progress_fn=None, on_chunk=None, resume=None,
                    dynamics=None):
  """Per-step rewards [episodes, T] and the observations reached [episodes, T, S] of the
  true-model planner at ``delay`` and ``horizon``, ``chunk`` steps per call (progress_fn(done)
  after each; ``on_chunk``, ``resume`` and ``dynamics`` as ``make_true_model_episodes``'s)."""
  cfg = PlannerConfig(horizon=horizon, population=population, elites=population // 10,
                      iterations=iterations, particles=1, propagation="expectation",
                      horizon_includes_delay=True)
  run = make_true_model_episodes(task, cfg, max_delay=max(delay, 1), steps=steps, per_step=True,
                                 chunk=chunk, dynamics=dynamics)
  keys = jax.random.split(jax.random.key(seed), episodes)
  if chunk is None:
    out = run(keys, delay, progress_fn=progress_fn)
  else:
    out = run(keys, delay, progress_fn=progress_fn, on_chunk=on_chunk, resume=resume)
  return np.asarray(out.reward), np.asarray(out.obs)


def settings(args, task) -> dict:
  """What a resumed run must share with the run it continues."""
  fixed = dict(env=args.env, population=args.population, iterations=args.iterations,
               steps=args.steps or task.episode_length, episodes=args.episodes, seed=args.seed,
               env_options=envs.options(args.env))
  if args.model != "mjx":              # files written before --model read as mjx
    fixed["model"] = args.model
  return fixed


def _as_json(x):
  """``x`` as it reads back from JSON (tuples as lists), for comparing with a file's."""
  return json.loads(json.dumps(x, sort_keys=True))


def save_partial(path: str, row: str, fixed: dict, done: int, leaves) -> None:
  """The row in progress after ``done`` steps: its settings and the state leaves (plain arrays:
  the episodes' state holds no PRNG keys), written to a temporary file and moved over ``path``
  (a crash mid-write leaves the last one whole)."""
  os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
  tmp = path + ".tmp.npz"
  np.savez(tmp, row=row, settings=json.dumps(fixed, sort_keys=True), done=done,
           count=len(leaves), **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(leaves)})
  os.replace(tmp, path)


def load_partial(path: str, row: str, fixed: dict):
  """(steps done, leaves) saved for ``row`` under the same settings, else None."""
  if not os.path.exists(path):
    return None
  with np.load(path) as z:
    if str(z["row"]) != row or json.loads(str(z["settings"])) != _as_json(fixed):
      return None
    return int(z["done"]), [z[f"leaf_{i}"] for i in range(int(z["count"]))]


def finished_rows(args, fixed: dict):
  """--resume: the rows and observations of ``--out`` / ``--obs-out``, which must hold a run
  with the same settings."""
  if not args.out or not os.path.exists(args.out):
    return [], {}
  with open(args.out) as f:
    doc = json.load(f)
  for k, v in _as_json(fixed).items():
    if doc.get(k) != v:
      sys.exit(f"--resume: {args.out} was written with {k}={doc.get(k)!r}, not {v!r}")
  observations = {}
  if args.obs_out and os.path.exists(args.obs_out):
    with np.load(args.obs_out) as z:
      observations = {k: z[k] for k in z.files}
  return doc["rows"], observations


def write(args, task, rows, observations):
  """The JSON of the rows so far (``--out``) and their observations (``--obs-out``)."""
  if args.obs_out:
    os.makedirs(os.path.dirname(os.path.abspath(args.obs_out)), exist_ok=True)
    np.savez_compressed(args.obs_out, **observations)
  if args.out:
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
      json.dump(dict(**settings(args, task), propagation="expectation (true dynamics)",
                     falls=dict(window=args.window, fallen=args.fallen) if args.falls else None,
                     rows=rows), f, indent=2)


def main(argv=None):
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--env", default="pendulum-mbbl")
  ap.add_argument("--delays", type=int, nargs="+", default=[1, 4, 8, 16])
  ap.add_argument("--horizons", type=int, nargs="+", default=[50],
                  help="planning horizons, pending steps included")
  ap.add_argument("--episodes", type=int, default=32)
  ap.add_argument("--population", type=int, default=500)
  ap.add_argument("--iterations", type=int, default=5, help="CEM iterations")
  ap.add_argument("--steps", type=int, default=None,
                  help="steps per episode (default: the task's episode length)")
  ap.add_argument("--seed", type=int, default=0)
  ap.add_argument("--falls", action="store_true",
                  help="also the step each episode falls (see --window, --fallen)")
  ap.add_argument("--window", type=int, default=50, help="--falls: steps averaged (default 50)")
  ap.add_argument("--fallen", type=float, default=-2.0,
                  help="--falls: the mean reward below which the walker lies (default -2)")
  ap.add_argument("--chunk", type=int, default=None,
                  help="steps per jitted call, a divisor of the steps (default: the largest "
                       "up to 10); the progress bar moves once per chunk")
  ap.add_argument("--model", choices=("mjx", "native"), default="mjx",
                  help="what the planner predicts with: the MJX task's true_dynamics, or the "
                       "same model on MuJoCo's C engine (CPU threads; MJX tasks only)")
  ap.add_argument("--threads", type=int, default=None,
                  help="--model native: CPU threads (default: every core)")
  ap.add_argument("--out", help="JSON file (rows and the settings)")
  ap.add_argument("--obs-out",
                  help=".npz file: each row's observations reached, key n{delay}_h{horizon}")
  ap.add_argument("--resume", action="store_true",
                  help="continue an interrupted run of the same settings: skip the rows in "
                       "--out and continue the row saved in OUT.partial.npz")
  args = ap.parse_args(argv)
  if args.resume and not args.out:
    sys.exit("--resume needs the --out of the run it continues")
  task = envs.make(args.env)
  try:
    jax.eval_shape(task.true_dynamics, np.zeros((1, task.observation_size), np.float32),
                   np.zeros((1, task.action_size), np.float32))
  except (AttributeError, NotImplementedError) as err:
    sys.exit(f"{args.env} has no true dynamics to plan with ({err})")
  dynamics = None
  if args.model == "native":
    from dats_jax.envs.native import native_dynamics
    try:
      dynamics = native_dynamics(task, args.threads)
    except (TypeError, NotImplementedError) as err:
      sys.exit(f"--model native: {err}")
  steps = args.steps or task.episode_length
  chunk = args.chunk or default_chunk(steps)
  if steps % chunk:
    sys.exit(f"--chunk {chunk} does not divide the {steps} steps")
  for n in args.delays:
    for h in args.horizons:
      if h <= n:
        sys.exit(f"horizon {h} leaves no action to optimise at delay {n}")
  fixed = settings(args, task)
  rows, observations = finished_rows(args, fixed) if args.resume else ([], {})
  done_rows = {(r["delay"], r["horizon"]) for r in rows}
  partial = args.out + ".partial.npz" if args.out else None
  chunked = {**fixed, "chunk": chunk}          # a saved row continues only with its chunk
  for n in args.delays:
    for h in args.horizons:
      if (n, h) in done_rows:
        continue
      name, t = f"n{n}_h{h}", time.perf_counter()
      saved = load_partial(partial, name, chunked) if args.resume else None
      on_chunk = None if partial is None else (
          lambda done, leaves, name=name: save_partial(partial, name, chunked, done, leaves))
      with tqdm(total=steps, initial=saved[0] if saved else 0, desc=f"n={n} H={h}", unit="step",
                leave=False) as bar:
        rewards, observations[name] = episode_rewards(
            task, n, h, args.episodes, args.seed, args.population, args.iterations, steps,
            chunk, lambda done: bar.update(done - bar.n), on_chunk=on_chunk, resume=saved,
            dynamics=dynamics)
      r = rewards.sum(axis=1)
      row = dict(delay=n, horizon=h, optimised_steps=h - n, mean=float(r.mean()),
                 std=float(r.std()), min=float(r.min()), max=float(r.max()),
                 below_zero=int((r < 0).sum()), episodes=int(r.size),
                 seconds=time.perf_counter() - t, returns=r.tolist(),
                 rewards=np.round(rewards, 5).tolist())
      if saved:
        row["resumed_after_step"] = saved[0]   # seconds: this process's part only
      line = (f"n={n:2d} H={h:3d} ({h - n:2d} optimised): {row['mean']:7.1f} ± {row['std']:5.1f}"
              f"  min {row['min']:7.1f}  below 0: {row['below_zero']}/{row['episodes']}")
      if args.falls:
        row["falls"] = [-1 if (f := first_below(e, args.window, args.fallen)) is None else f
                        for e in rewards]
        line += f"  fall steps (-1: none): {row['falls']}"
      rows.append(row)
      print(line, flush=True)
      write(args, task, rows, observations)
      if partial is not None and os.path.exists(partial):
        os.remove(partial)             # the row is in --out now


if __name__ == "__main__":
  main()
