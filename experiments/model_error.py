"""How well a run's last models predicted its last trial, step by step: is a fall the model's?

The checkpoint's models are the ones that planned the last trial (each trial fits, then acts),
and that trial's transitions were not in their fit. From every step s of each run's last
episode, the ensemble's expectation is rolled open loop through the executed actions for k
steps and compared with the observation the plant reached; the error per dimension is divided
by that dimension's spread over the run's buffer and averaged over dimensions. Printed for each
run: the fall step (see ``prefix_returns.py --falls``) and the mean error over the walking steps
well before it, the 50 steps before it, and the 100 from it (the whole trial if it never falls);
with ``--per-dim`` also each observation dimension's mean error over the trial.

  python experiments/model_error.py RUN_DIR [--k 1 15] [--per-dim] [--out FILE.json]

Writes RUN_DIR/model_error.png (error per start step, each run, the fall marked) unless --no-plot.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import sys

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from prefix_returns import finish_axes, load_full_trials  # noqa: E402  (sibling scripts)
from replan_horizon import first_below  # noqa: E402


def open_loop_errors(model, model_state, obs, action, next_obs, k: int, scale,
                     per_dim: bool = False):
  """[T - k + 1] mean over dimensions of |prediction - plant| / scale ([T - k + 1, S] without
  the mean if ``per_dim``), where the prediction rolls the ensemble's expectation k steps from
  obs[s] through action[s : s + k] ([T, S], [T, A], [T, S], scale [S])."""
  starts = obs.shape[0] - k + 1
  o = obs[:starts]
  for j in range(k):
    o = model.predict(None, model_state, o, action[j:j + starts], mode="expectation")
  err = jnp.abs(o - next_obs[k - 1:k - 1 + starts]) / scale
  return err if per_dim else jnp.mean(err, axis=-1)


def last_trial(run_dir: pathlib.Path, window: int = 50, fallen: float = -2.0):
  """(config, experiment, state, runs) of the run in ``run_dir``; per run {'delay', 'fall',
  'data': (obs [T, S], action [T, A], next_obs [T, S]) of the last trial, 'scale': [S] std of
  next_obs over the buffer}."""
  cfg, exp, state = load_full_trials(run_dir)
  T, done = exp.T, state.trial
  if done < 2:
    raise SystemExit(f"{run_dir}: needs a finished model-based trial (after the random one)")
  b, lo = state.buffer, (done - 1) * T
  runs = []
  for run in range(len(cfg.run_delays)):
    data = tuple(jnp.asarray(a[run, lo:lo + T]) for a in (b.obs, b.action, b.next_obs))
    rewards = np.asarray(exp.task.reward_fn(*data))
    runs.append({"delay": int(cfg.run_delays[run]), "fall": first_below(rewards, window, fallen),
                 "data": data, "scale": jnp.std(b.next_obs[run, :done * T], axis=0) + 1e-6})
  return cfg, exp, state, runs


def run_errors(model, model_states, runs, ks, per_dim: bool = False):
  """Per run: {k: [T - k + 1]} open-loop errors of run r's model (``model_states``' row r);
  [T - k + 1, S] without the mean over dimensions if ``per_dim``."""
  return [{k: np.asarray(open_loop_errors(
              model, jax.tree_util.tree_map(lambda x: x[r], model_states), *run["data"], k,
              run["scale"], per_dim)) for k in ks} for r, run in enumerate(runs)]


def last_trial_errors(run_dir: pathlib.Path, ks, window: int = 50, fallen: float = -2.0,
                      per_dim: bool = False):
  """Per run: {'delay', 'fall', 'errors': {k: [T - k + 1]}} for the checkpoint's last trial,
  and 'per_dim': {k: [S]} (each dimension's error averaged over the starts) if ``per_dim``."""
  _, exp, state, runs = last_trial(run_dir, window, fallen)
  errs = run_errors(exp.model, state.model, runs, ks, per_dim)
  out = []
  for r, e in zip(runs, errs):
    out.append({"delay": r["delay"], "fall": r["fall"],
                "errors": {k: v.mean(axis=-1) for k, v in e.items()} if per_dim else e})
    if per_dim:
      out[-1]["per_dim"] = {k: v.mean(axis=0) for k, v in e.items()}
  return out


def phase_means(err: np.ndarray, fall: int | None, k: int) -> dict:
  """Mean error over starts in [20, fall - 50 - k), [fall - 50 - k, fall - k) (the predicted
  step lands in the 50 steps before the fall) and [fall, fall + 100); all starts if no fall."""
  if fall is None:
    return {"all": float(err.mean())}
  def mean(a, b):
    a, b = max(a, 0), min(b, err.size)
    return float(err[a:b].mean()) if b > a else None
  return {"walking": mean(20, fall - 50 - k), "before_fall": mean(fall - 50 - k, fall - k),
          "after_fall": mean(fall, fall + 100)}


def error_parser(description: str, out_help: str) -> argparse.ArgumentParser:
  """The options of the scripts that score a run's models on its last trial: RUN_DIR, --k,
  --window and --fallen (the fall detector's), --out."""
  ap = argparse.ArgumentParser(description=description)
  ap.add_argument("run_dir", type=pathlib.Path)
  ap.add_argument("--k", type=int, nargs="+", default=[1, 15], help="open-loop steps")
  ap.add_argument("--window", type=int, default=50)
  ap.add_argument("--fallen", type=float, default=-2.0)
  ap.add_argument("--out", type=pathlib.Path, help=out_help)
  return ap


def main(argv=None) -> int:
  ap = error_parser(__doc__.splitlines()[0], "JSON file (per run: fall, phase means)")
  ap.add_argument("--per-dim", action="store_true",
                  help="also each observation dimension's error over the whole trial")
  ap.add_argument("--no-plot", action="store_true")
  args = ap.parse_args(argv)
  if min(args.k) < 1:
    raise SystemExit(f"--k must be positive, got {args.k}")
  runs = last_trial_errors(args.run_dir, args.k, args.window, args.fallen, args.per_dim)
  rows = []
  for i, r in enumerate(runs):
    phases = {k: phase_means(r["errors"][k], r["fall"], k) for k in args.k}
    rows.append({"run": i, "delay": r["delay"], "fall": r["fall"], "phases": phases})
    text = "; ".join(f"k={k}: " + ", ".join(f"{name} {v:.3f}" if v is not None else f"{name} -"
                                            for name, v in p.items()) for k, p in phases.items())
    print(f"run {i} (n = {r['delay']}), fall at {r['fall']}: {text}")
    if args.per_dim:
      rows[-1]["per_dim"] = {k: [round(float(v), 4) for v in d] for k, d in r["per_dim"].items()}
      for k, d in r["per_dim"].items():
        print(f"  k={k} by dimension: " + " ".join(f"{v:.2f}" for v in d)
              + f"; largest at {np.argsort(d)[::-1][:5].tolist()}")
  if args.out:
    args.out.write_text(json.dumps({"run_dir": str(args.run_dir), "window": args.window,
                                    "fallen": args.fallen, "rows": rows}, indent=1))
  if not args.no_plot:
    _plot(args.run_dir / "model_error.png", runs, args.k)
  return 0


def _plot(path, runs, ks):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  fig, axes = plt.subplots(1, len(ks), figsize=(5 * len(ks), 3.6), squeeze=False)
  for ax, k in zip(axes[0], ks):
    for i, r in enumerate(runs):
      line, = ax.plot(r["errors"][k], lw=0.8, label=f"run {i} (n={r['delay']})")
      if r["fall"] is not None:
        ax.axvline(r["fall"], color=line.get_color(), ls="--", lw=0.8)
    ax.set_title(f"{k}-step open-loop error (dashed: the fall)", fontsize=10)
  save_error_axes(fig, axes[0], path)


def save_error_axes(fig, axes, path):
  """Log scale, labels and grid on a row of error-per-start-step axes; saves and closes."""
  finish_axes(fig, axes, path, "start step of the last trial", "mean |error| / buffer std",
              log=True)


if __name__ == "__main__":
  sys.exit(main())
