"""``dats-jax transfer``: Table 1 as checkpointed run folders, resumable."""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

from dats_jax.cli.pooling import config_differences, shared_seed
from dats_jax.cli.train import (CHECKPOINT, CONFIG, OVERRIDES, TASK_OPTIONS, UsageError,
                                _devices, _prepare_out, _progress, _train_folder, given_flags,
                                resolve_config)

TRANSFER_SPEC = "transfer_args.json"
MODELS_CONFIG = "models_config.json"   # a re-planned table's copy of its models' run config


def cmd_transfer(args) -> int:
  """Table 1 as run folders: OUT/train (the DATS sweep at the train delays), OUT/baselines/
  ALGO-dN (model-free baselines retrained at each test delay), each checkpointed after every
  trial, so ``--resume OUT`` continues an interrupted table; then the evaluation."""
  from dats_jax.transfer import baseline_rows, transfer_config, transfer_table

  if args.models:
    return _replan(args)
  if args.resume:
    out = Path(args.resume)
    if args.out and Path(args.out) != out:
      raise UsageError("--resume DIR continues DIR; leave out --out (or give the same DIR)")
    given = given_flags(args, [f for f, _, _, _ in OVERRIDES + TASK_OPTIONS])
    given += [f for f, v in (("--train-delays", args.train_delays),
                             ("--test-delays", args.test_delays),
                             ("--test-horizon", args.test_horizon),
                             ("--baselines", args.baselines)) if v is not None]
    if given:
      raise UsageError(f"{', '.join(given)} cannot change on --resume")
    spec, config = _read_folder("--resume", out)
  else:
    spec = {"train_delays": args.train_delays or [1, 2, 4, 8],
            "test_delays": args.test_delays or [1, 2, 4, 8, 16],
            "baselines": args.baselines or [], "preset": args.preset,
            "test_horizon": args.test_horizon}
    base = resolve_config(args, "dats", spec["train_delays"][0])
    try:
      config = transfer_config(base, spec["train_delays"], spec["test_delays"],
                               spec["test_horizon"])
    except ValueError as err:
      raise UsageError(str(err)) from None
    out = Path(args.out or f"runs/{config.env}-transfer-{time.strftime('%Y%m%d-%H%M%S')}")
    _prepare_out(out)
    (out / TRANSFER_SPEC).write_text(json.dumps(spec, indent=2) + "\n")
    (out / "train").mkdir()   # its config now, so that a Ctrl-C during compiles can resume
    (out / "train" / CONFIG).write_text(json.dumps(config.to_dict(), indent=2) + "\n")
  devices = _devices(args)
  ahead = args.compile_ahead
  exp, state = _train_folder(out / "train", config, devices,
                             resume=(out / "train" / CHECKPOINT).exists(), compile_ahead=ahead)
  result = transfer_table(exp, state, spec["test_delays"],
                          test_horizon=spec.get("test_horizon"), devices=devices)

  def final_metrics(name, n, cfg_b):   # each baseline in its own resumable run folder
    folder = out / "baselines" / f"{name}-d{n}"
    folder.mkdir(parents=True, exist_ok=True)
    return _train_folder(folder, cfg_b, devices, resume=(folder / CHECKPOINT).exists(),
                         compile_ahead=ahead)[1].history[-1]

  result["baselines"] = baseline_rows(config, spec["baselines"], spec["test_delays"],
                                      final_metrics)
  result.update(env=config.env, seeds=config.seeds, preset=spec.get("preset"))
  write_table(out, result, title=f"{config.env}: DATS, {result['transitions_per_model']} "
              "transitions")
  print(f"wrote {out}/transfer.json, transfer.csv, transfer.png", file=sys.stderr)
  return 0


def _read_folder(flag: str, folder: Path):
  """(transfer spec, the sweep's TrainConfig) of the transfer folder ``folder``, which
  ``flag`` named; UsageError for anything else, a re-planned table included."""
  from dats_jax.trainer import TrainConfig
  try:
    spec = json.loads((folder / TRANSFER_SPEC).read_text())
    source = spec.get("models_from")
    config = None if source is not None else TrainConfig.from_dict(
        json.loads((folder / "train" / CONFIG).read_text()))
  except FileNotFoundError as err:
    raise UsageError(f"{flag} {folder}: not a transfer folder (no "
                     f"{Path(err.filename).name})") from None
  except (ValueError, TypeError, KeyError, AttributeError) as err:
    raise UsageError(f"{flag} {folder}: unreadable transfer files ({err})") from None
  if source is not None:
    raise UsageError(f"{flag} {folder}: that table re-planned the models of {source} and " + (
        "has nothing to resume; run its --models command again" if flag == "--resume"
        else f"holds none itself; use --models {source}"))
  return spec, config


def _replan(args) -> int:
  """``--models DIR``: the finished table DIR's models planning at other test delays or with
  another test horizon, without training (``--out``: a new folder). The pending buffer DIR's
  models were trained with bounds the test delays."""
  from dats_jax.trainer import make_experiment
  from dats_jax.transfer import check_test_settings, transfer_table

  src = Path(args.models)
  given = given_flags(args, [f for f, _, _, _ in OVERRIDES + TASK_OPTIONS])
  given += [f for f, v in (("--train-delays", args.train_delays), ("--resume", args.resume),
                           ("--baselines", args.baselines)) if v is not None]
  if given:
    raise UsageError(f"{', '.join(given)} cannot be given with --models (the models come "
                     f"trained from {src}; only --test-delays and --test-horizon change)")
  spec, config = _read_folder("--models", src)
  if not (src / "train" / CHECKPOINT).exists():
    raise UsageError(f"--models {src}: its training has no checkpoint yet; run "
                     f"`dats-jax transfer --resume {src}` first")
  test_delays = args.test_delays or spec["test_delays"]
  test_horizon = args.test_horizon if args.test_horizon is not None else spec.get("test_horizon")
  try:
    check_test_settings(config, test_delays, test_horizon,
                        buffer=config.max_delay or max(config.delays))
  except ValueError as err:
    raise UsageError(f"--models {src}: {err}") from None
  out = Path(args.out or f"runs/{config.env}-replan-{time.strftime('%Y%m%d-%H%M%S')}")
  _prepare_out(out, hint="choose another --out")
  devices = _devices(args)
  exp = make_experiment(config, devices=devices)
  try:
    state = exp.load_checkpoint(src / "train" / CHECKPOINT)
  except ValueError as err:
    raise UsageError(f"--models {src}: {err}") from None
  if state.trial <= config.trials:
    raise UsageError(f"--models {src}: its training stopped after trial {state.trial - 1} of "
                     f"{config.trials}; finish it with `dats-jax transfer --resume {src}`")
  print(f"dats-jax: {src}'s models ({config.env}, trained at delays "
        f"{' '.join(map(str, config.delays))}) planning at delays "
        f"{' '.join(map(str, test_delays))} -> {out}", file=sys.stderr)
  with _progress(len(test_delays), 0, "test delays") as bar:
    def progress(stage, info):
      bar.set_postfix(n=info["test_delay"])
      bar.update(1)
    result = transfer_table(exp, state, test_delays, progress_fn=progress,
                            test_horizon=test_horizon, devices=devices)
  result.update(env=config.env, seeds=config.seeds, preset=spec.get("preset"),
                models_from=str(src))
  # Written once the table is whole: an interrupted re-plan leaves an empty --out to reuse.
  (out / MODELS_CONFIG).write_text(json.dumps(config.to_dict(), indent=2) + "\n")
  (out / TRANSFER_SPEC).write_text(json.dumps(
      {**spec, "test_delays": list(test_delays), "test_horizon": test_horizon,
       "baselines": [], "models_from": str(src)}, indent=2) + "\n")
  write_table(out, result, title=f"{config.env}: DATS, {result['transitions_per_model']} "
              f"transitions, horizon {result['test_horizon']}")
  print(f"wrote {out}/transfer.json, transfer.csv, transfer.png", file=sys.stderr)
  return 0


def write_table(out: Path, result: dict, title: str) -> None:
  """transfer.json, transfer.csv (rows: test delay; columns: train delay, then the baselines;
  cells: mean ± std over seeds) and transfer.png (the heat map) into ``out``."""
  from dats_jax.cli.plots import transfer_heatmap
  (out / "transfer.json").write_text(json.dumps(result, indent=2) + "\n")
  with open(out / "transfer.csv", "w", newline="") as f:
    w = csv.writer(f)
    names = list(result["baselines"])
    w.writerow(["test_delay \\ train_delay"] + [str(i) for i in result["train_delays"]] + names)
    for r, (n, row, srow) in enumerate(zip(result["test_delays"], result["mean"],
                                           result["std"])):
      extra = []
      for b in names:
        m, s_ = result["baselines"][b]["mean"][r], result["baselines"][b]["std"][r]
        extra.append("n/a" if m is None else f"{m:.2f} ± {s_:.2f}")
      w.writerow([n] + [f"{m:.2f} ± {s:.2f}" for m, s in zip(row, srow)] + extra)
  transfer_heatmap(result, out / "transfer.png", title=title)


def cmd_table(args) -> int:
  """Table 1 of transfer folders that differ only in their seeds, pooled into one (``--out``)."""
  from dats_jax.transfer import pool_tables
  tables, configs, specs = [], [], []
  for d in map(Path, args.tables):
    try:
      tables.append(json.loads((d / "transfer.json").read_text()))
      spec = json.loads((d / TRANSFER_SPEC).read_text())
      replanned = spec.pop("models_from", None) is not None   # a --models table
      configs.append(json.loads((d / (MODELS_CONFIG if replanned else f"train/{CONFIG}"))
                                .read_text()))
    except FileNotFoundError as err:
      raise UsageError(f"{d} is not a finished transfer folder (no "
                       f"{Path(err.filename).relative_to(d)})") from None
    except ValueError as err:
      raise UsageError(f"{d}: unreadable transfer files ({err})") from None
    specs.append(spec)
    differ = sorted(k for k in set(spec) | set(specs[0]) if spec.get(k) != specs[0].get(k))
    if differ:
      raise UsageError(f"cannot pool {d} with {args.tables[0]}: their transfer options differ "
                       f"({', '.join(differ)})")
    differ = config_differences(configs[0], configs[-1])
    if differ:
      raise UsageError(f"cannot pool {d} with {args.tables[0]}: their runs differ in "
                       f"{', '.join(differ)}")
  shared = shared_seed(configs)
  if shared is not None:
    raise UsageError(f"two tables share --seed {shared}, so their seeds would count twice")
  try:
    result = pool_tables(tables)
  except ValueError as err:
    raise UsageError(f"cannot pool these tables: {err}") from None
  result["pooled_from"] = [{"folder": d, "seed": c["seed"], "seeds": c["seeds"]}
                           for d, c in zip(args.tables, configs)]
  out = Path(args.out)
  _prepare_out(out, hint="choose another --out")
  write_table(out, result, title=f"{result['env']}: DATS, {result['transitions_per_model']} "
              f"transitions, {result['seeds']} seeds")
  print(f"wrote {out}/transfer.json, transfer.csv, transfer.png ({result['seeds']} seeds)",
        file=sys.stderr)
  return 0
