"""Would a bigger ensemble have predicted the fall? Refit other model sizes on a run's own data.

``model_error.py`` showed that the models which planned a run's last trial predict badly in the
steps before its fall. This script replays the run's model training with another ensemble (a
preset's sizes): from the same initial key, trained after each trial t = 1 .. last - 1 on the
first t trials of the run's buffer with that trial's training key (as ``dats-jax train`` did),
then rolled open loop through the last trial's executed actions like ``model_error.py``. The
data stay the ones the run's planner collected; only the model changes. ``run`` (the run's own
ensemble, the first by default) replays the fit that produced the checkpoint's models: its
errors are model_error.py's, and the largest parameter difference from the checkpoint is printed.

  python experiments/model_capacity.py RUN_DIR [--ensembles run paper paper@20] [--k 1 15] [--out F.json]

An ensemble is "run" or a preset's name, optionally with "@EPOCHS" for that many training epochs
after each trial instead of its own (``run@E`` with the run's own E replays the run exactly):
is the model too small, or trained too little?

Prints, per ensemble and run, the phase means (walking, the 50 steps before the fall, after it),
the fit's time, and writes RUN_DIR/model_capacity.png unless --no-plot. ``--replan`` also plans
one fresh episode per run with each ensemble's models (the run's planner, at ``--horizon`` if
given, and delays; the same keys for every ensemble; no training) and prints its return and
fall step.
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from model_error import (error_parser, last_trial, phase_means, run_errors,  # noqa: E402
                         save_error_axes)
from replan_horizon import first_below, plan_episodes  # noqa: E402

from dats_jax.config import TrainConfig  # noqa: E402
from dats_jax.models import DynamicsModel, EnsembleConfig  # noqa: E402
from dats_jax.presets import PRESETS, preset  # noqa: E402


def replay_fit(exp, state, ensemble: EnsembleConfig, trials: int, progress=None):
  """[runs] model states of ``ensemble`` fitted as the run fitted its own after each of trials
  1 .. trials - 1 (buffer cut to t * T rows, trial t's training key). Returns (model, states)."""
  model = DynamicsModel(ensemble, exp.model.obs_size, exp.model.action_size,
                        exp.model.obs_preproc)
  train = jax.jit(jax.vmap(model._train))
  keys = jax.vmap(lambda k: jax.random.fold_in(k, 2**31 - 1))(state.seed_keys)
  ms = jax.vmap(model.init)(keys)
  for t in range(1, trials):
    key_train, _ = exp._trial_keys(state, t)
    size = jnp.full_like(state.buffer.size, t * exp.T)
    ms, _ = train(key_train, ms, state.buffer._replace(size=size))
    if progress is not None:
      jax.block_until_ready(ms)
      progress(t)
  return model, jax.block_until_ready(ms)


def ensemble_config(spec: str, cfg: TrainConfig) -> EnsembleConfig:
  """The ensemble of ``spec``: "run" (the run's own) or a preset's name, each optionally with
  "@EPOCHS" (training epochs after each trial instead of the ensemble's own)."""
  name, at, epochs = spec.partition("@")
  if name not in ("run",) + PRESETS or (at and not (epochs.isdigit() and int(epochs) > 0)):
    raise SystemExit(f"--ensembles: {spec!r} is not run or one of {PRESETS}, optionally with "
                     "@EPOCHS (a positive integer)")
  ens = cfg.ensemble if name == "run" else dataclasses.replace(
      cfg.ensemble, **preset(name, cfg.env, cfg.algo)["ensemble"])
  return dataclasses.replace(ens, epochs=int(epochs)) if at else ens


def capacity_errors(run_dir: pathlib.Path, ensembles, ks, window=50, fallen=-2.0,
                    progress=None):
  """{'falls': [runs], 'delays', 'ensembles': {name: {'hidden', 'fit_s', 'state', 'errors': [runs]
  of {k: [T - k + 1]}}}, 'checkpoint': the run's model states} for the run's last trial;
  ``ensembles`` holds ``ensemble_config`` specs."""
  cfg, exp, state, runs = last_trial(run_dir, window, fallen)
  done = state.trial
  out = {"falls": [r["fall"] for r in runs], "delays": [r["delay"] for r in runs],
         "ensembles": {}, "checkpoint": state.model}
  for name in ensembles:
    ens = ensemble_config(name, cfg)
    t0 = time.perf_counter()
    model, ms = replay_fit(exp, state, ens, done,
                           None if progress is None else lambda t, n=name: progress(n, t, done))
    fit_s = time.perf_counter() - t0
    out["ensembles"][name] = {"hidden": list(ens.hidden_sizes), "epochs": ens.epochs,
                              "fit_s": fit_s, "state": ms,
                              "errors": run_errors(model, ms, runs, ks), "config": ens}
  return out


def replan(run_dir: pathlib.Path, ensemble: EnsembleConfig, model_state, seed: int,
           horizon: int | None = None):
  """(returns [runs], rewards [runs, T], seconds) of one fresh episode per run planned with
  ``model_state`` (an ``ensemble``'s [runs] states) by the run's own planner (at ``horizon``
  if given) and delays."""
  cfg = TrainConfig.from_dict(json.loads((run_dir / "config.json").read_text()))
  return plan_episodes(dataclasses.replace(cfg, ensemble=ensemble), model_state,
                       jax.random.split(jax.random.key(seed), cfg.runs), horizon)


def main(argv=None) -> int:
  ap = error_parser(__doc__.splitlines()[0], "JSON file (per ensemble and run: phases)")
  ap.add_argument("--ensembles", nargs="+", default=["run", "paper"],
                  help="run: the run's own ensemble (replays its fit); or a preset's; "
                       "NAME@EPOCHS trains each fit for EPOCHS epochs")
  ap.add_argument("--replan", action="store_true",
                  help="also plan one fresh episode per run with each ensemble's models")
  ap.add_argument("--seed", type=int, default=12345, help="keys of the --replan episodes")
  ap.add_argument("--horizon", type=int, help="the --replan planner's horizon (default: the run's)")
  ap.add_argument("--no-plot", action="store_true")
  args = ap.parse_args(argv)
  if min(args.k) < 1:
    raise SystemExit(f"--k must be positive, got {args.k}")
  from tqdm import tqdm
  bars = {}

  def progress(name, t, done):
    if name not in bars:
      bars[name] = tqdm(total=done - 1, desc=f"refit {name}", unit="trial", file=sys.stderr)
    bars[name].update(1)
    if t == done - 1:
      bars[name].close()

  cfg = TrainConfig.from_dict(json.loads((args.run_dir / "config.json").read_text()))
  for spec in args.ensembles:
    ensemble_config(spec, cfg)  # a bad spec fails before any fit
  res = capacity_errors(args.run_dir, args.ensembles, args.k, args.window, args.fallen, progress)
  if "run" in res["ensembles"]:
    diff = jax.tree_util.tree_map(lambda a, b: float(jnp.max(jnp.abs(a - b))),
                                  res["ensembles"]["run"]["state"].params, res["checkpoint"].params)
    print(f"run's ensemble replayed: largest parameter difference from the checkpoint's "
          f"{max(jax.tree_util.tree_leaves(diff)):.2e}")
  rows = []
  for name, p in res["ensembles"].items():
    for r, errs in enumerate(p["errors"]):
      fall = res["falls"][r]
      phases = {k: phase_means(errs[k], fall, k) for k in args.k}
      rows.append({"ensemble": name, "hidden": p["hidden"], "epochs": p["epochs"],
                   "fit_s": p["fit_s"], "run": r,
                   "delay": res["delays"][r], "fall": fall, "phases": phases})
      text = "; ".join(f"k={k}: " + ", ".join(f"{n} {v:.3f}" if v is not None else f"{n} -"
                                              for n, v in ph.items()) for k, ph in phases.items())
      print(f"{name} {p['hidden']} (fit {p['fit_s']:.0f} s) run {r} (n = {res['delays'][r]}),"
            f" fall at {fall}: {text}")
  replans = []
  for name, p in res["ensembles"].items() if args.replan else ():
    returns, rewards, secs = replan(args.run_dir, p["config"], p["state"], args.seed,
                                    args.horizon)
    falls = [first_below(r, args.window, args.fallen) for r in rewards]
    replans.append({"ensemble": name, "horizon": args.horizon, "returns": returns.tolist(),
                    "fall": falls,
                    "seconds_with_compile": round(secs, 1)})
    print(f"{name} replanned (seed {args.seed}, {secs:.0f} s with the compile): returns "
          f"{np.round(returns, 1).tolist()}, fall at {falls}")
  if args.out:
    args.out.write_text(json.dumps({"run_dir": str(args.run_dir), "window": args.window,
                                    "fallen": args.fallen, "rows": rows, "replan": replans,
                                    "seed": args.seed}, indent=1))
  if not args.no_plot:
    _plot(args.run_dir / "model_capacity.png", res, max(args.k))
  return 0


def _plot(path, res, k):
  import matplotlib
  matplotlib.use("Agg")
  import matplotlib.pyplot as plt
  runs = len(res["falls"])
  fig, axes = plt.subplots(1, runs, figsize=(5 * runs, 3.6), squeeze=False)
  for r, ax in enumerate(axes[0]):
    for name, p in res["ensembles"].items():
      ax.plot(p["errors"][r][k], lw=0.8, label=f"{name} {'x'.join(map(str, p['hidden']))}")
    if res["falls"][r] is not None:
      ax.axvline(res["falls"][r], color="k", ls="--", lw=0.8)
    ax.set_title(f"run {r} (n={res['delays'][r]}): {k}-step error (dashed: the fall)",
                 fontsize=10)
  save_error_axes(fig, axes[0], path)


if __name__ == "__main__":
  sys.exit(main())
