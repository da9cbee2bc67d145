"""``dats-jax train`` and ``dats-jax plot``: runs, their output folders and progress bars."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import json
import os
import sys
import time
from pathlib import Path

from dats_jax import presets
from dats_jax.writer import BackgroundWriter

CONFIG, METRICS, SUMMARY = "config.json", "metrics.jsonl", "summary.csv"
ENVIRONMENT = "environment.json"   # one provenance record per start (first run, each resume)
CHECKPOINT, MODEL, CURVE = "checkpoint.msgpack", "model.msgpack", "learning_curve.png"
LOCK = ".lock"
SUMMARY_FIELDS = ["trial", "env_steps", "return_mean", "return_std", "model_train_nll",
                  "ms_per_action", "train_s", "rollout_s", "wall_s"]

# (flag, TrainConfig path, type, help)
OVERRIDES = [
    ("trials", "trials", int, "planning trials after the one random trial"),
    ("seeds", "seeds", int, "independent seeds, vmapped in one computation"),
    ("seed", "seed", int, "base random seed"),
    ("max-delay", "max_delay", int, "static bound D_max on the delay (default: --delay)"),
    ("episode-length", "episode_length", int, "steps per trial T (default: the task's)"),
    ("horizon", "planner.horizon", int,
     "planning horizon H; under the presets (the paper's code) it counts the n pending steps, "
     "so H - n actions are optimised"),
    ("population", "planner.population", int, "CEM population N"),
    ("elites", "planner.elites", int, "CEM elites K"),
    ("iterations", "planner.iterations", int, "CEM iterations"),
    ("alpha", "planner.alpha", float, "CEM momentum: new = alpha * old + (1 - alpha) * elite"),
    ("particles", "planner.particles", int, "trajectory-sampling particles P"),
    ("propagation", "planner.propagation", str, "ts1, tsinf, expectation (E) or single (DS)"),
    ("planner-dtype", "planner.compute_dtype", str,
     "float32 or bfloat16: operand type of the model's matmuls while planning (float8_e4m3fn, "
     "float8_e5m2: fp8 operands emulated on kernel xla, a precision study, not faster)"),
    ("planner-kernel", "planner.kernel", str,
     "xla, fused, fused-split, wgmma, rollout or wgmma-rollout: the ensemble's layers as XLA "
     "matmuls or one Pallas kernel (GPU; fused-split pads hidden sizes to multiples of 16, not "
     "powers of two; wgmma: Hopper's warp-group MMA via Mosaic GPU, needs --planner-dtype "
     "bfloat16); rollout: the whole horizon in one kernel (E, single and TSinf propagation); "
     "wgmma-rollout: the same on Hopper's warp-group MMA (TSinf, bfloat16)"),
    ("planner-unroll", "planner.unroll", int, "horizon steps per device-loop iteration"),
    ("planner-block-rows", "planner.block_rows", int,
     "Pallas kernels: rows per kernel instance (a power of two >= 16)"),
    ("planner-warps", "planner.num_warps", int, "Pallas kernels: Triton warps per instance"),
    ("planner-activations", "planner.activations", str,
     "wgmma-rollout: hidden activations between layers in smem (default) or registers (more "
     "room for the weight ring; experimental)"),
    ("planner-swish", "planner.swish", str,
     "wgmma kernels: swish computed through one approximate tanh an element (tanh, their "
     "default; the same function), exactly (exact), or on packed bf16 pairs (tanh-bf16: "
     "half the instructions, bf16 rounding inside; experimental; with --planner-dtype "
     "float8_e4m3fn tanh-f16 on float16 pairs instead)"),
    ("planner-mma", "planner.mma", str,
     "wgmma kernels: each weight chunk's MMAs overlapping the previous chunk's wait "
     "(overlap, their default) or serial"),
    ("planner-chunks", "planner.half_chunks", str,
     "wgmma-rollout with smem activations: each weight chunk streamed whole or as two halves "
     "of the columns (halves: twice the ring slots; staggered: also each layer's left half's "
     "swish during its right half's last MMAs; pipelined: and its right half's during the "
     "next layer's first MMAs, experimental); default: staggered for hidden layers padded to "
     "256 (e.g. 200 units) with overlapping MMAs, else whole"),
    ("planner-draws", "planner.draws", str,
     "wgmma-rollout: TSinf's noise drawn in the kernel from two seed words a member (kernel, "
     "the default), by XLA before it and read by the kernel each step (xla), or in the kernel "
     "while the heads' last product runs (kernel-early, experimental; with --planner-dtype "
     "float8_e4m3fn while the last hidden layer's runs, the default there unstaggered)"),
    ("planner-hidden-multiple", "planner.hidden_multiple", int,
     "wgmma-rollout: hidden layers padded to a multiple of 64 (default) or 16 (experimental: "
     "208 for 200 units, 0.69x the multiply-adds; whole chunks); with --planner-dtype "
     "float8_e4m3fn 32 (the default there unless staggered: 224 for 200 units, 3% faster "
     "than 256 on an H200) or 64 (hidden layers padded to a multiple of 128)"),
    ("planner-turns", "planner.turns", str,
     "wgmma-rollout at 128 rows: on or off: its two compute warp groups take turns to issue "
     "their MMAs (default: on for --planner-dtype float8_e4m3fn, where it took a plan 3% less "
     "time on an H100, off for bfloat16, where it is experimental)"),
    ("planner-state-columns", "planner.state_columns", int,
     "--planner-dtype float8_e4m3fn: the kernel's padded state columns, 32 or 64 (default: "
     "32 where there are at most 32 state dimensions, 64 otherwise)"),
    ("planner-carry-states", "planner.carry_states", str,
     "--planner-dtype float8_e4m3fn: on (default) or off: the kernel keeps each step's states "
     "in registers for the next step's first layer (the same plans; with its early draws "
     "x0.899 of the plan time on an H200)"),
    ("planner-candidate-actions", "planner.candidate_actions", str,
     "--planner-dtype float8_e4m3fn: on (default where it fits) or off: the kernel's action "
     "operand one row a candidate, copied in the kernel to the candidate's particles (the "
     "same plans; x0.944 of the plan time on an H200)"),
    ("planner-paired-draws", "planner.paired_draws", str,
     "--planner-dtype float8_e4m3fn: on (default) or off: the kernel takes two noise draws "
     "from each hash, Box-Muller's cosine and sine (half the hashes; other draws from the "
     "same distribution; x0.986 of the plan time on an H200)"),
    ("planner-live-units", "planner.live_units", str,
     "--planner-dtype float8_e4m3fn: on (default) or off: the kernel computes each layer's "
     "swish for the model's units only and stores zeros in the padding (the same plans; "
     "x0.979 of the plan time on an H200)"),
    ("planner-cem-unroll", "planner.cem_unroll", int,
     "CEM iterations per device-loop iteration (the iterations: no loop; longer compile)"),
    ("ensemble-size", "ensemble.ensemble_size", int, "ensemble members E"),
    ("hidden", "ensemble.hidden_sizes", str, "hidden widths, comma-separated (e.g. 200,200)"),
    ("epochs", "ensemble.epochs", int, "training epochs per trial"),
    ("batch-size", "ensemble.batch_size", int, "model minibatch size"),
    ("lr", "ensemble.learning_rate", float, "Adam learning rate"),
    ("holdout", "ensemble.holdout_fraction", float, "hold-out fraction for validation"),
    ("agent-hidden", "sac.hidden_sizes", str, "model-free: hidden widths (e.g. 256,256)"),
    ("agent-lr", "sac.learning_rate", float, "model-free: Adam learning rate"),
    ("agent-batch-size", "sac.batch_size", int, "model-free: minibatch size"),
    ("num-envs", "sac.num_envs", int, "model-free: parallel episodes per trial"),
    ("updates-per-step", "sac.updates_per_step", int, "model-free: gradient steps per step"),
]


# Task options (envs.options): (flag, option, type, help); recorded in the config's env_options.
TASK_OPTIONS = [
    ("contacts", "contacts", str, "MJX tasks: which geoms touch the floor: gymnasium (every part "
     "of the robot, as gymnasium's and the paper's models; default) or brax (brax's trimmed "
     "set, the only one before 2026-12-17)"),
    ("solver", "solver", str, "MJX tasks: the constraint solver's budget: converged (MuJoCo's "
     "defaults, as gymnasium's and the paper's models; the next observation follows from the "
     "observation and action; default) or brax (brax's 1-4 iterations, the only one before "
     "2026-12-18)"),
    ("n-frames", "n_frames", int, "MJX tasks: physics steps per action (default: gymnasium's "
     "frame skip)"),
]


def given_flags(args, flags) -> list[str]:
  """The ``--flag`` of each of ``flags`` that the command line set."""
  return [f"--{f}" for f in flags if getattr(args, f.replace("-", "_"), None) is not None]


class UsageError(ValueError):
  """Bad input from the command line: one line on stderr, exit code 2."""


def add_run_options(p, with_delay=True):
  p.add_argument("--env", default="pendulum", help="task name (see `dats-jax envs`)")
  if with_delay:
    p.add_argument("--delay", type=int, default=None, help="action delay n (default 1; "
                   "pets: 0)")
    p.add_argument("--delays", type=int, nargs="+", default=None, metavar="N",
                   help="a delay sweep: --seeds runs at each of these delays, vmapped in one "
                   "computation (dats, pets-blind; instead of --delay); writes by_delay/nN/")
    p.add_argument("--obs-delay", type=int, default=None,
                   help="observation delay k: the agent sees s_{t-k} (dats, pets-blind, "
                   "wpets, sac-aug, rtac; default 0; beyond the paper)")
  p.add_argument("--preset", default="quick", choices=presets.PRESETS,
                 help="hyperparameters: quick (CPU minutes) or paper (the paper's code)")
  for flag, _, typ, text in OVERRIDES + TASK_OPTIONS:
    p.add_argument(f"--{flag}", type=typ, default=None, help=text)
  p.add_argument("--initial-action", type=float, default=None,
                 help="fill the initial pending actions c_0..c_{n-1} with this value")
  p.add_argument("--devices", default=None,
                 help="shard the seeds over N local devices, or 'all' (seeds must divide)")
  p.add_argument("--compile-ahead", default="auto", choices=["auto", "on", "off"],
                 help="compile the first learning trial's training step and planner on "
                 "background threads from the start, beside trial 0 and each other (on), or "
                 "when the trial reaches them, one after the other (off); auto (default): on "
                 "where an accelerator computes, off on the CPU")
  p.add_argument("--distributed", action="store_true",
                 help="call jax.distributed.initialize() first (multi-host; see README); "
                 "without the three options below JAX detects SLURM, Open MPI, etc.")
  p.add_argument("--coordinator", help="multi-host: address:port of process 0")
  p.add_argument("--num-processes", type=int, help="multi-host: number of processes")
  p.add_argument("--process-id", type=int, help="multi-host: this process's index")


def _set(d: dict, path: str, value):
  keys = path.split(".")
  for k in keys[:-1]:
    d = d.setdefault(k, {})
  d[keys[-1]] = value


def default_delay(args) -> int:
  """The run's (first) delay from `train`'s options: --delays' first, --delay, or the algorithm's
  default (0 for pets and sac, 1 otherwise)."""
  if getattr(args, "delays", None):
    return args.delays[0]
  if args.delay is not None:
    return args.delay
  return 0 if args.algo in ("pets", "sac") else 1


def resolve_config(args, algo: str, delay: int):
  """The TrainConfig from preset + overrides (raises UsageError on bad values)."""
  from dats_jax import envs
  from dats_jax.envs import names
  from dats_jax.trainer import TrainConfig
  if args.env not in names():
    raise UsageError(f"unknown task {args.env!r}; valid tasks: {', '.join(names())}")
  d = presets.preset(args.preset, args.env, algo)
  d.update(algo=algo, env=args.env, delay=delay)
  if getattr(args, "delays", None) is not None:
    d["delays"] = list(args.delays)
  if getattr(args, "obs_delay", None) is not None:
    d["obs_delay"] = args.obs_delay
  options = {key: getattr(args, flag.replace("-", "_")) for flag, key, _, _ in TASK_OPTIONS}
  d["env_options"] = {k: v for k, v in options.items() if v is not None} or None
  for flag, path, _, _ in OVERRIDES:
    value = getattr(args, flag.replace("-", "_"))
    if value is None:
      continue
    if path in ("ensemble.hidden_sizes", "sac.hidden_sizes"):
      try:
        value = tuple(int(v) for v in value.split(","))
      except ValueError:
        raise UsageError(f"--{flag} takes comma-separated integers, got {value!r}") from None
      if path == "ensemble.hidden_sizes":
        _set(d, "ensemble.weight_decays",
             (d["ensemble"]["weight_decays"][0],) * (len(value) + 1))
    if path == "planner.half_chunks":
      from dats_jax.planning import CHUNK_LAYOUTS
      if value not in CHUNK_LAYOUTS:
        *names, last = CHUNK_LAYOUTS
        raise UsageError(f"--{flag} takes {', '.join(names)} or {last}, got {value!r}")
      _set(d, "planner.stagger", CHUNK_LAYOUTS[value]["stagger"])
      value = CHUNK_LAYOUTS[value]["half_chunks"]
    if path in ("planner.turns", "planner.carry_states", "planner.candidate_actions",
                "planner.paired_draws", "planner.live_units"):
      if value not in ("on", "off"):
        raise UsageError(f"--{flag} takes on or off, got {value!r}")
      value = value == "on"
    _set(d, path, value)
  if args.initial_action is not None:
    try:
      a = envs.make(args.env, **(d["env_options"] or {})).action_size
    except ValueError as err:
      raise UsageError(str(err)) from None
    rows = max(args.delays) if getattr(args, "delays", None) else delay
    d["initial_actions"] = [[args.initial_action] * a] * rows
  try:
    # every option written out, as in a stored config (from_dict reads a missing one as old)
    d["env_options"] = envs.options(args.env, d["env_options"])
    return TrainConfig.from_dict(d)
  except (ValueError, TypeError) as err:
    raise UsageError(str(err)) from None


def _prepare_out(out: Path, hint: str | None = None):
  if out.exists() and (not out.is_dir() or any(out.iterdir())):
    raise UsageError(f"--out {out} exists and is not empty; " + (
        hint or f"pass --resume {out} to continue that run, or choose another --out"))
  try:
    out.mkdir(parents=True, exist_ok=True)
    probe = out / ".write-test"
    probe.write_text("")
    probe.unlink()
  except OSError as err:
    raise UsageError(f"cannot write to --out {out}: {err.strerror or err}") from None


def _write_summary(out: Path, rows):
  tmp = out / (SUMMARY + ".tmp")
  with open(tmp, "w", newline="") as f:
    w = csv.DictWriter(f, fieldnames=SUMMARY_FIELDS)
    w.writeheader()
    for r in rows:
      w.writerow({"trial": r["trial"], "env_steps": r["train/env_steps"],
                  "return_mean": f"{r['eval/return_mean']:.4f}",
                  "return_std": f"{r['eval/return_std']:.4f}",
                  "model_train_nll": f"{r.get('model/train_nll', float('nan')):.5g}",
                  "ms_per_action": f"{r['time/ms_per_action']:.3f}",
                  "train_s": f"{r['time/train_s']:.3f}", "rollout_s": f"{r['time/rollout_s']:.3f}",
                  "wall_s": f"{r.get('time/wall_s', 0.0):.2f}"})
  os.replace(tmp, out / SUMMARY)


def run_label(cfg: dict) -> str:
  """'dats (n=1)', or 'dats (n=1, k=2)' with an observation delay k, for legends; a sweep:
  'dats (n=1,2,4)'; a task with brax's contacts or solver: 'dats (n=1, brax contacts, brax
  solver)'."""
  lag = f", k={cfg['obs_delay']}" if cfg.get("obs_delay") else ""
  n = ",".join(map(str, cfg["delays"])) if cfg.get("delays") else cfg["delay"]
  options = cfg.get("env_options") or {}
  extra = "".join(f", {options[k]} {k}" for k, default in
                  (("contacts", "gymnasium"), ("solver", "converged"))
                  if options.get(k, default) != default)
  return f"{cfg['algo']} (n={n}{lag}{extra})"


def _by_delay(config, rows):
  """A sweep's runs split by delay: [(n, config dict of the runs at n, their metrics rows)]."""
  from dats_jax.trainer import metrics_at_delay
  cfg = config.to_dict()
  return [(n, {**cfg, "delay": n, "delays": None},
           [metrics_at_delay(r, config, n) for r in rows]) for n in config.delays]


def _curves(config, rows):
  """(label, rows) per curve: one for a run, one per delay for a sweep."""
  if not config.delays:
    return [(run_label(config.to_dict()), rows)]
  return [(run_label(one), part) for _, one, part in _by_delay(config, rows)]


def _write_run_files(out: Path, config, rows):
  """summary.csv and learning_curve.png of a run folder; a sweep also gets by_delay/nN/ (its
  config, metrics.jsonl and summary.csv: the runs at delay N, a folder `dats-jax plot` reads)
  and one curve per delay."""
  from dats_jax.cli.plots import learning_curves
  _write_summary(out, rows)
  for n, one, part in _by_delay(config, rows) if config.delays else ():
    sub = out / "by_delay" / f"n{n}"
    sub.mkdir(parents=True, exist_ok=True)
    (sub / CONFIG).write_text(json.dumps(one, indent=2) + "\n")
    tmp = sub / (METRICS + ".tmp")
    tmp.write_text("".join(json.dumps(r) + "\n" for r in part))
    os.replace(tmp, sub / METRICS)
    _write_summary(sub, part)
  title = f"{config.env}: delay sweep" if config.delays else config.env
  learning_curves(_curves(config, rows), out / CURVE, title=title)


def _progress(total, initial, desc):
  from tqdm import tqdm
  return tqdm(total=total, initial=initial, desc=desc, unit="trial", file=sys.stderr,
              dynamic_ncols=True, disable=None)


@contextlib.contextmanager
def _folder_lock(out: Path):
  """Holds an exclusive lock on ``out/.lock`` while a run writes to ``out``.

  Two processes training into one folder (say a ``--resume`` while the first run still goes)
  would overwrite each other's checkpoint; the second one gets a UsageError instead. The lock
  is the operating system's (``flock``), so it goes with the process, crashed or killed; the
  file stays behind, holding the last holder's pid. No lock where ``fcntl`` is missing.
  """
  try:
    import fcntl
  except ImportError:  # not POSIX: run unlocked
    yield
    return
  f = open(out / LOCK, "a+")
  try:
    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
  except OSError:
    f.seek(0)
    pid = f.read().strip()
    f.close()
    raise UsageError(f"{out} is in use by another dats-jax process"
                     f"{f' (pid {pid})' if pid else ''}; wait for it or stop it first") from None
  try:
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    yield
  finally:
    f.close()   # closing releases the lock


def _record_start(out: Path, trial: int):
  """Appends this start's provenance (versions, device, commit, date) to ENVIRONMENT: a run
  resumed elsewhere or after an upgrade says which trials ran under what."""
  from dats_jax.provenance import environment

  path = out / ENVIRONMENT
  try:
    starts = json.loads(path.read_text())
  except (OSError, ValueError):
    starts = []
  starts = starts if isinstance(starts, list) else []
  starts.append({"from_trial": trial, **environment()})
  tmp = path.with_suffix(".tmp")
  tmp.write_text(json.dumps(starts, indent=2) + "\n")
  os.replace(tmp, path)


def _train_folder(out: Path, config, devices, resume: bool, compile_ahead: str = "auto"):
  """Runs ``config`` in the run folder ``out`` to its last trial (``resume``: from the folder's
  checkpoint), checkpointing and rewriting the metrics, summary and plot after every trial,
  with a progress bar; ``out`` is locked against a second process meanwhile.
  ``compile_ahead`` ("auto", "on", "off"): whether the first learning trial compiles on
  background threads from the start (``Experiment.compile_ahead``; auto: off the CPU).
  Returns (experiment, final state)."""
  with _folder_lock(out):
    return _train_locked_folder(out, config, devices, resume, compile_ahead)


def _train_locked_folder(out: Path, config, devices, resume: bool, compile_ahead: str):
  from dats_jax.trainer import make_experiment, wants_compile_ahead

  try:
    exp = make_experiment(config, devices=devices)
  except ValueError as err:
    raise UsageError(str(err)) from None
  if resume:
    try:
      state = exp.load_checkpoint(out / CHECKPOINT)
    except ValueError as err:
      raise UsageError(str(err)) from None
    rows = list(state.history)
    # The checkpoint is the record: rewrite the metrics from it (a crash between the
    # checkpoint and the metrics line would otherwise lose or repeat a line).
    with open(out / METRICS, "w") as f:
      f.writelines(json.dumps(r) + "\n" for r in rows)
  else:
    state = exp.init()
    rows = []
  if wants_compile_ahead({"auto": None, "on": True, "off": False}[compile_ahead]):
    exp.compile_ahead(state)
  (out / CONFIG).write_text(json.dumps(config.to_dict(), indent=2) + "\n")
  _record_start(out, state.trial)
  lag = f", observation delay {config.obs_delay}" if config.obs_delay else ""
  ns = (f"delays {' '.join(map(str, config.delays))}" if config.delays
        else f"delay {config.delay}")
  each = " at each delay" if config.delays else ""
  print(f"dats-jax: {config.algo} on {config.env}, {ns}{lag}, {config.seeds} seed(s){each}, "
        f"{config.trials} trials x {exp.T} steps -> {out}", file=sys.stderr)
  start = time.perf_counter() - (rows[-1].get("time/wall_s", 0.0) if rows else 0.0)
  bar = _progress(config.trials + 1, state.trial,
                  f"{config.algo} {config.env} {run_label(config.to_dict()).split(' ', 1)[1]}")
  # On an accelerator the checkpoint, summary and plot of trial t are written while trial
  # t + 1 runs; leaving the loop (Ctrl-C included) waits for them, so the folder always holds
  # a whole trial.
  with bar, BackgroundWriter() as writer:
    while state.trial <= config.trials:
      state, metrics = exp.run_trial(state)
      metrics["time/wall_s"] = time.perf_counter() - start
      state = state._replace(history=state.history[:-1] + (metrics,))
      rows.append(metrics)
      writer.submit(_write_trial, exp, out, config, state, list(rows))
      bar.set_postfix(ret=f"{metrics['eval/return_mean']:.1f}",
                      ms_act=f"{metrics['time/ms_per_action']:.1f}")
      bar.update(1)
  exp.save_models(out / MODEL, state)
  return exp, state


def _write_trial(exp, out: Path, config, state, rows):
  """A finished trial's files: checkpoint first (the record a resume trusts), then its
  metrics line, the summary and the plot."""
  exp.save_checkpoint(out / CHECKPOINT, state)
  with open(out / METRICS, "a") as f:
    f.write(json.dumps(rows[-1]) + "\n")
  _write_run_files(out, config, rows)


def cmd_train(args) -> int:
  from dats_jax.trainer import TrainConfig

  if args.resume:
    out = Path(args.resume)
    if args.out and Path(args.out) != out:
      raise UsageError("--resume DIR continues DIR; leave out --out (or give the same DIR)")
    given = given_flags(args, [f for f, _, _, _ in OVERRIDES + TASK_OPTIONS if f != "trials"])
    given += [f for f, v in (("--delay", args.delay), ("--delays", args.delays),
                             ("--obs-delay", args.obs_delay)) if v is not None]
    if given:
      raise UsageError(f"{', '.join(given)} cannot change on --resume (only --trials can)")
    try:
      config = TrainConfig.from_dict(json.loads((out / CONFIG).read_text()))
    except FileNotFoundError:
      raise UsageError(f"--resume {out}: no {CONFIG} there") from None
    except (ValueError, TypeError) as err:
      raise UsageError(f"--resume {out}: unreadable {CONFIG} ({err})") from None
    if args.trials is not None:
      config = dataclasses.replace(config, trials=args.trials)
  else:
    if args.delays is not None and args.delay is not None:
      raise UsageError("give --delay N or --delays N [N ...], not both")
    config = resolve_config(args, args.algo, default_delay(args))
    lag = f"-k{config.obs_delay}" if config.obs_delay else ""
    ns = "-".join(map(str, config.delays)) if config.delays else config.delay
    out = Path(args.out or f"runs/{config.env}-{config.algo}-d{ns}{lag}-"
               f"{time.strftime('%Y%m%d-%H%M%S')}")
    _prepare_out(out)

  state = _train_folder(out, config, _devices(args), resume=bool(args.resume),
                        compile_ahead=args.compile_ahead)[1]
  rows = list(state.history)
  last = rows[-1]
  print(f"final trial return {last['eval/return_mean']:.1f} ± {last['eval/return_std']:.1f} "
        f"(random trial: {rows[0]['eval/return_mean']:.1f}); wrote {out}/{CURVE}",
        file=sys.stderr)
  return 0


def _devices(args):
  if args.distributed:
    import jax
    jax.distributed.initialize(coordinator_address=args.coordinator,
                               num_processes=args.num_processes, process_id=args.process_id)
  if args.devices is None or args.devices == "all":
    return args.devices
  try:
    return int(args.devices)
  except ValueError:
    raise UsageError(f"--devices takes a positive integer or 'all', got {args.devices!r}") \
        from None


def load_curves(runs, pool: bool) -> list[tuple[str, dict, list[dict]]]:
  """(label, config dict, metrics rows) per curve of the run folders ``runs``: one per run, one
  per delay of a sweep; labels that would clash across differing settings name them, and with
  ``pool`` the runs that differ only in their seeds are merged (raises UsageError on a folder
  that is not a run's or on runs that cannot be pooled)."""
  from dats_jax.cli.pooling import distinguish_labels, pool_seeds
  from dats_jax.config import with_implicit_options
  curves = []
  for d in runs:
    path = Path(d) / METRICS
    try:
      rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
      cfg = with_implicit_options(json.loads((Path(d) / CONFIG).read_text()))
    except FileNotFoundError as err:
      raise UsageError(f"{d} is not a run folder (missing {Path(err.filename).name})") from None
    except ValueError as err:
      raise UsageError(f"{d}: unreadable run files ({err})") from None
    if cfg.get("delays"):  # a sweep: one curve per delay
      from dats_jax.trainer import TrainConfig
      config = TrainConfig.from_dict(cfg, strict=False)   # only read, never run
      curves += [(run_label(one), one, part) for _, one, part in _by_delay(config, rows)]
    else:
      curves.append((run_label(cfg), cfg, rows))
  curves = distinguish_labels(curves)
  return pool_seeds(curves) if pool else curves


def cmd_plot(args) -> int:
  from dats_jax.cli.plots import learning_curves
  curves = load_curves(args.runs, args.pool_seeds)
  out = args.out or str(Path(args.runs[0]) / "comparison.png")
  learning_curves([(label, rows) for label, _, rows in curves], out, title=args.title,
                  references=tuple(args.reference or ()))
  print(f"wrote {out}", file=sys.stderr)
  return 0
