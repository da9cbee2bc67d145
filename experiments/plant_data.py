"""Were the data what the models lacked? Refit a run's models with the plant planner's transitions.

``model_capacity.py`` found that on Ant neither a bigger ensemble nor a longer fit of the run's
own data predicts the torso well enough to plan a gait, while the same planner with the plant
itself runs fast. This script tests the remaining reading, that the run's planner never reached
the states a gait passes through: it plans ``--episodes`` episodes with the plant (the run's CEM
sizes and horizon, expectation over the true dynamics, at the run's delay), keeps their
transitions (``--data``, rewritten after each episode; an interrupted call's episodes are read
back and the rest collected), and then, from the checkpoint's models, fits once more for
``--epochs`` epochs with the same key on

  - ``run``: the run's buffer alone (the control: a longer fit, no new data), and
  - ``plant xR``: the run's buffer plus the first ``--train-episodes`` plant episodes' rows,
    repeated R times for each R of ``--repeat`` (oversampled: one episode is a percent of a
    run's buffer).

For the checkpoint's models and each refit it prints the open-loop error on the held-out plant
episodes (mean |prediction - plant| / the run's buffer std, over all dimensions and on
``--dim``, k = 1 and 15 steps) and, with ``--replan``, the return of one fresh episode per run
planned with those models (the run's planner, same keys for every model).

  python experiments/plant_data.py RUN_DIR --data F.npz [--episodes 2] [--steps 100]
      [--train-episodes 1] [--epochs 20] [--repeat 1 10] [--replan] [--out F.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from model_error import open_loop_errors  # noqa: E402  (sibling scripts)
from prefix_returns import load_full_trials  # noqa: E402
from replan_horizon import plan_episodes  # noqa: E402

from dats_jax.models import DynamicsModel, ReplayBuffer  # noqa: E402
from dats_jax.planning import make_true_model_episodes  # noqa: E402

FIELDS = ("obs", "action", "next_obs", "reward")


def plant_episode_fn(task, planner_config, delay: int, steps: int, chunk: int | None = None):
  """``episode(key, progress_fn=None)``: {'obs' [1, T, S], 'action' [1, T, A], 'next_obs'
  [1, T, S], 'reward' [1, T]} of one episode planned with the plant (``planner_config``'s CEM,
  expectation over ``task.true_dynamics``) at ``delay``; 'action' is what the plant executed.
  One episode a call: in a batch, the MJX solver's loop would run each step until the
  slowest episode's contacts converged."""
  cfg = dataclasses.replace(planner_config, propagation="expectation", particles=1)
  run = make_true_model_episodes(task, cfg, max_delay=max(delay, 1), steps=steps,
                                 per_step=True, chunk=chunk)

  def episode(key, progress_fn=None):
    out = run(key[None], delay, progress_fn=progress_fn)
    return {"obs": np.asarray(out.prev_obs), "action": np.asarray(out.action),
            "next_obs": np.asarray(out.obs), "reward": np.asarray(out.reward)}
  return episode


def collect(episode, keys, data: dict | None = None, on_episode=None, progress_fn=None) -> dict:
  """The episodes of ``keys`` [E] (``plant_episode_fn``'s ``episode``) appended to ``data``
  (the first episodes already collected, or None): episode e from keys[e], the ones ``data``
  holds skipped; ``on_episode(data so far)`` after each (to save it), ``progress_fn(e,
  steps_done)`` during each."""
  have = 0 if data is None else data["obs"].shape[0]
  for e in range(have, keys.shape[0]):
    one = episode(keys[e], None if progress_fn is None
                  else lambda done, e=e: progress_fn(e, done))
    data = one if data is None else {k: np.concatenate([data[k], one[k]]) for k in FIELDS}
    if on_episode is not None:
      on_episode(data)
  return data


def with_rows(buffer: ReplayBuffer, obs, action, next_obs, repeat: int = 1) -> ReplayBuffer:
  """[runs] buffers holding each run's valid rows, then ``repeat`` (R >= 0) copies of the rows
  obs [M, S], action [M, A], next_obs [M, S] (the same for every run); capacity = the valid
  rows + R M."""
  size = np.asarray(buffer.size)
  if not np.all(size == size[0]):
    raise ValueError(f"the runs' buffers hold different numbers of rows: {size.tolist()}")
  n, runs = int(size[0]), size.shape[0]
  add = [np.broadcast_to(np.tile(x, (repeat, 1)), (runs,) + (repeat * x.shape[0], x.shape[1]))
         for x in (obs, action, next_obs)]
  cat = [jnp.concatenate([b[:, :n], a], axis=1)
         for b, a in zip((buffer.obs, buffer.action, buffer.next_obs), add)]
  total = jnp.full((runs,), n + add[0].shape[1], jnp.int32)
  return ReplayBuffer(*cat, size=total, cursor=total % cat[0].shape[1])


def refit(exp, model_states, buffer: ReplayBuffer, epochs: int, keys):
  """[runs] model states: one more fit of ``epochs`` epochs from ``model_states`` on ``buffer``
  ([runs] each), run r with ``keys[r]``. Returns (model, states)."""
  ens = dataclasses.replace(exp.model.config, epochs=epochs)
  model = DynamicsModel(ens, exp.model.obs_size, exp.model.action_size, exp.model.obs_preproc)
  states, _ = jax.jit(jax.vmap(model._train))(keys, model_states, buffer)
  return model, jax.block_until_ready(states)


def held_out_errors(model, model_states, data: dict, scale, ks, dim: int) -> dict:
  """{k: {'all', 'dim'}}: open-loop error (see model_error.py) on every held-out episode of
  ``data`` ([E, T, ...]), averaged over the runs' models, the episodes and the start steps."""
  out = {}
  for k in ks:
    errs = []
    for r in range(scale.shape[0]):
      ms = jax.tree_util.tree_map(lambda x: x[r], model_states)
      for e in range(data["obs"].shape[0]):
        errs.append(np.asarray(open_loop_errors(
            model, ms, jnp.asarray(data["obs"][e]), jnp.asarray(data["action"][e]),
            jnp.asarray(data["next_obs"][e]), k, scale[r], per_dim=True)))
    err = np.stack(errs)        # [runs * held-out episodes, T - k + 1, S]
    out[k] = {"all": float(err.mean()), "dim": float(err[..., dim].mean())}
  return out


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
  ap.add_argument("run_dir", type=pathlib.Path)
  ap.add_argument("--data", type=pathlib.Path, required=True,
                  help=".npz of the plant episodes: rewritten after each one; if it exists, "
                       "its episodes are read and only the missing ones collected")
  ap.add_argument("--episodes", type=int, default=2, help="plant episodes to collect")
  ap.add_argument("--steps", type=int, default=100, help="steps per plant episode")
  ap.add_argument("--train-episodes", type=int, default=1,
                  help="plant episodes added to the fit; the rest are held out")
  ap.add_argument("--seed", type=int, default=0, help="keys of the plant episodes")
  ap.add_argument("--chunk", type=int, default=10, help="plant steps per jitted call")
  ap.add_argument("--epochs", type=int, default=20, help="epochs of the one extra fit")
  ap.add_argument("--repeat", type=int, nargs="+", default=[1, 10],
                  help="copies of the plant rows in each 'plant' fit")
  ap.add_argument("--k", type=int, nargs="+", default=[1, 15], help="open-loop steps")
  ap.add_argument("--dim", type=int, default=13,
                  help="observation dimension reported apart (13: Ant's forward velocity)")
  ap.add_argument("--replan", action="store_true",
                  help="also plan one fresh episode per run with each set of models")
  ap.add_argument("--replan-seed", type=int, default=12345)
  ap.add_argument("--out", type=pathlib.Path, help="JSON file of the figures")
  args = ap.parse_args(argv)
  if not 0 < args.train_episodes < args.episodes:
    raise SystemExit(f"--train-episodes must be in [1, --episodes - 1 = {args.episodes - 1}] "
                     "so that one episode at least is held out")
  if min(args.repeat) < 1 or min(args.k) < 1 or args.epochs < 1:
    raise SystemExit("--repeat, --k and --epochs must be positive")
  if args.steps % args.chunk:
    raise SystemExit(f"--chunk {args.chunk} does not divide the {args.steps} steps")
  cfg, exp, state = load_full_trials(args.run_dir)
  if not 0 <= args.dim < exp.model.obs_size:
    raise SystemExit(f"--dim must be in [0, {exp.model.obs_size - 1}]")
  delay = int(cfg.run_delays[0])
  from tqdm import tqdm

  data = None
  if args.data.exists():
    with np.load(args.data) as f:
      data = {k: f[k] for k in FIELDS}
    if data["obs"].shape[0] > args.episodes or data["obs"].shape[1] != args.steps:
      raise SystemExit(f"{args.data} holds {data['obs'].shape[:2]} (episodes, steps), not up "
                       f"to ({args.episodes}, {args.steps}); remove it or pass its sizes")
    print(f"read {data['obs'].shape[0]} plant episodes from {args.data}")
  if data is None or data["obs"].shape[0] < args.episodes:
    t0 = time.perf_counter()
    args.data.parent.mkdir(parents=True, exist_ok=True)
    episode = plant_episode_fn(exp.task, cfg.planner, delay, args.steps, args.chunk)
    with tqdm(total=args.episodes * args.steps, desc="plant episodes", unit="step",
              file=sys.stderr) as bar:
      bar.update(0 if data is None else data["obs"].shape[0] * args.steps)
      data = collect(episode, jax.random.split(jax.random.key(args.seed), args.episodes), data,
                     on_episode=lambda d: np.savez_compressed(args.data, **d),
                     progress_fn=lambda e, done: bar.update(e * args.steps + done - bar.n))
    print(f"plant episodes at n = {delay}: returns {np.round(data['reward'].sum(1), 1).tolist()}"
          f" in {args.steps} steps ({time.perf_counter() - t0:.0f} s); wrote {args.data}")
  train = {k: data[k][:args.train_episodes].reshape(-1, data[k].shape[-1])
           for k in ("obs", "action", "next_obs")}
  held = {k: v[args.train_episodes:] for k, v in data.items()}

  rows_n = state.trial * exp.T
  scale = jnp.std(state.buffer.next_obs[:, :rows_n], axis=1) + 1e-6      # [runs, S]
  keys = jax.random.split(jax.random.key(args.seed + 1), cfg.runs)
  fits = {"checkpoint": (exp.model, state.model, None)}
  for r in [0] + args.repeat:          # 0: the control, the run's rows alone
    t0 = time.perf_counter()
    model, ms = refit(exp, state.model, with_rows(state.buffer, *train.values(), repeat=r),
                      args.epochs, keys)
    fits[f"plant x{r}" if r else "run"] = (model, ms, time.perf_counter() - t0)
  results = []
  for name, (model, ms, secs) in fits.items():
    row = {"models": name, "fit_s": secs, "errors": held_out_errors(model, ms, held, scale,
                                                                    args.k, args.dim)}
    text = "; ".join(f"k={k}: all {e['all']:.3f}, dim {args.dim} {e['dim']:.3f}"
                     for k, e in row["errors"].items())
    if args.replan:
      p_cfg = dataclasses.replace(cfg, ensemble=model.config)
      returns, _, rsecs = plan_episodes(p_cfg, ms, jax.random.split(
          jax.random.key(args.replan_seed), cfg.runs))
      row["replan_returns"] = np.asarray(returns).tolist()
      text += f"; replanned {np.round(returns, 1).tolist()} ({rsecs:.0f} s)"
    print(f"{name:12s} held-out plant error {text}")
    results.append(row)
  if args.out:
    args.out.write_text(json.dumps({
        "run_dir": str(args.run_dir), "data": str(args.data), "delay": delay,
        "episodes": args.episodes, "steps": args.steps, "train_episodes": args.train_episodes,
        "seed": args.seed, "epochs": args.epochs, "dim": args.dim,
        "plant_returns": data["reward"].sum(1).tolist(), "replan_seed": args.replan_seed,
        "rows": results}, indent=1))
  return 0


if __name__ == "__main__":
  sys.exit(main())
