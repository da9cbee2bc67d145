"""The dats-jax command line: outputs, resume, bad input, and a learning check."""

import csv
import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import dats_jax
from dats_jax import envs, trainer, writer
from dats_jax.cli import main
from dats_jax.models import load_model
from dats_jax.planning import make_true_model_episodes

TINY = ["--episode-length", "20", "--horizon", "5", "--population", "12", "--elites", "3",
        "--iterations", "2", "--particles", "5", "--hidden", "16", "--epochs", "2"]


def _run(args, capsys):
  code = main(args)
  err = capsys.readouterr().err
  return code, err


@pytest.mark.parametrize("algo, delay, obs_delay", [
    ("dats", 2, 0), ("pets", 0, 0), ("pets-blind", 1, 0), ("wpets", 1, 0), ("dats", 1, 2)])
def test_train_writes_every_output(tmp_path, capsys, algo, delay, obs_delay):
  out = tmp_path / "run"
  lag = ["--obs-delay", str(obs_delay)] if obs_delay else []
  lag += ["--compile-ahead", "on"] if algo == "wpets" else []   # as on a GPU: threads compile
  code, err = _run(["train", "--algo", algo, "--delay", str(delay), "--trials", "1",
                    "--seeds", "2", "--out", str(out)] + lag + TINY, capsys)
  assert code == 0, err
  assert ("observation delay 2" in err) == (obs_delay == 2)
  cfg = json.loads((out / "config.json").read_text())
  assert cfg["algo"] == algo and cfg["delay"] == delay and cfg["seeds"] == 2
  assert cfg["obs_delay"] == obs_delay
  (start,) = json.loads((out / "environment.json").read_text())
  assert start["from_trial"] == 0 and start["jax"] == jax.__version__
  assert start["mujoco_mjx"] and start["brax"] and start["device"].startswith("cpu")
  rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
  assert [r["trial"] for r in rows] == [0, 1]
  assert all(len(r["eval/returns"]) == 2 for r in rows)
  with open(out / "summary.csv") as f:
    summary = list(csv.DictReader(f))
  assert len(summary) == 2 and float(summary[1]["env_steps"]) == 40
  assert (out / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  model, _ = load_model(out / "model.msgpack")
  assert model.config.hidden_sizes == (16,)


def test_delay_sweep_writes_a_folder_per_delay(tmp_path, capsys, monkeypatch):
  out = tmp_path / "sweep"
  code, err = _run(["train", "--delays", "1", "3", "--trials", "1", "--seeds", "1",
                    "--out", str(out)] + TINY, capsys)
  assert code == 0, err
  assert "delays 1 3, 1 seed(s) at each delay" in err
  rows = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
  for n, r in ((1, 0), (3, 1)):
    sub = out / "by_delay" / f"n{n}"
    cfg = json.loads((sub / "config.json").read_text())
    assert cfg["delay"] == n and cfg["delays"] is None
    part = [json.loads(line) for line in (sub / "metrics.jsonl").read_text().splitlines()]
    assert [p["eval/returns"] for p in part] == [[row["eval/returns"][r]] for row in rows]
  assert _run(["plot", str(out / "by_delay" / "n1"), str(out / "by_delay" / "n3"), "--out",
               str(tmp_path / "c.png")], capsys)[0] == 0
  from dats_jax.cli import plots
  drawn = []
  monkeypatch.setattr(plots, "learning_curves", lambda runs, *a, **k: drawn.extend(runs))
  assert _run(["plot", str(out)], capsys)[0] == 0   # the sweep's folder: a curve per delay
  assert [label for label, _ in drawn] == ["dats (n=1)", "dats (n=3)"]
  assert [r["eval/returns"] for r in drawn[1][1]] == [[row["eval/returns"][1]] for row in rows]
  code, err = _run(["train", "--resume", str(out), "--delays", "1"], capsys)
  assert code == 2 and "--delays cannot change on --resume" in err
  code, err = _run(["train", "--delay", "1", "--delays", "1", "2", "--out",
                    str(tmp_path / "x")] + TINY, capsys)
  assert code == 2 and "not both" in err


def _interrupt_second_trial(monkeypatch):
  """Makes the second Experiment.run_trial call raise KeyboardInterrupt (Ctrl-C); returns the
  real method. The run files are written in the background, as on a GPU, so the interrupt
  lands while trial 0's checkpoint may still be being written."""
  monkeypatch.setattr(writer, "overlap_by_default", lambda: True)
  real, calls = trainer.Experiment.run_trial, {"n": 0}

  def flaky(self, state, delay=None):
    calls["n"] += 1
    if calls["n"] == 2:
      raise KeyboardInterrupt
    return real(self, state, delay)

  monkeypatch.setattr(trainer.Experiment, "run_trial", flaky)
  return real


def test_a_run_folder_in_use_by_another_process_is_refused(tmp_path, capsys):
  """A second process (here: a lock held by this one) cannot train into a folder in use."""
  fcntl = pytest.importorskip("fcntl")
  out = tmp_path / "run"
  out.mkdir()
  (out / "config.json").write_text(json.dumps(trainer.TrainConfig(env="pendulum").to_dict()))
  with open(out / ".lock", "a+") as held:
    fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
    held.write("12345\n")
    held.flush()
    code, err = _run(["train", "--resume", str(out)], capsys)
  assert code == 2 and "in use by another dats-jax process (pid 12345)" in err
  assert not (out / "metrics.jsonl").exists()


def test_resume_after_interruption_matches_uninterrupted(tmp_path, capsys, monkeypatch):
  args = ["train", "--delay", "1", "--trials", "2"] + TINY
  assert _run(args + ["--out", str(tmp_path / "a")], capsys)[0] == 0
  real = _interrupt_second_trial(monkeypatch)
  code, err = _run(args + ["--out", str(tmp_path / "b")], capsys)
  assert code == 130 and "--resume" in err
  # Trial 0's files were complete when the command returned.
  assert len((tmp_path / "b" / "metrics.jsonl").read_text().splitlines()) == 1
  assert len(list(csv.DictReader(open(tmp_path / "b" / "summary.csv")))) == 1
  monkeypatch.setattr(trainer.Experiment, "run_trial", real)
  assert _run(["train", "--resume", str(tmp_path / "b")], capsys)[0] == 0
  read = lambda d: [json.loads(x)["eval/returns"]
                    for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
  assert read("a") == read("b")
  starts = json.loads((tmp_path / "b" / "environment.json").read_text())
  assert [s["from_trial"] for s in starts] == [0, 1]   # the resume added its own record


@pytest.mark.parametrize("extra, match", [
    (["--env", "nope"], "unknown task 'nope'"),
    (["--delay", "-1"], "delay must be a non-negative integer"),
    (["--population", "10", "--elites", "20"], "elites (20) must be in"),
    (["--horizon", "0"], "horizon must be >= 1"),
    (["--propagation", "magic"], "propagation must be one of"),
    (["--lr", "-1"], "learning_rate must be positive and finite, got -1.0"),
    (["--algo", "sac", "--delay", "0", "--agent-lr", "0"], "learning_rate must be positive"),
    (["--algo", "sac", "--delay", "0", "--agent-hidden", "0"], "hidden_sizes must be positive"),
    (["--particles", "2"], "particles (2) must be a multiple of the ensemble's elite members (5)"),
    (["--planner-kernel", "cuda"], "kernel must be one of xla, fused, fused-split, wgmma, rollout, wgmma-rollout"),
    (["--planner-unroll", "0"], "unroll must be >= 1"),
    (["--planner-block-rows", "24"], "block_rows must be a power of two >= 16"),
    (["--planner-warps", "3"], "num_warps must be a power of two"),
    (["--obs-delay", "-2"], "obs_delay must be a non-negative integer"),
    (["--algo", "pets", "--delay", "0", "--obs-delay", "1"], "not by pets, the undelayed"),
    (["--delay", "4", "--horizon", "4"], "counts the 4 pending steps"),
    (["--delay", "2", "--obs-delay", "2", "--horizon", "4"], "counts the 4 pending steps"),
    (["--contacts", "brax"], "task 'pendulum' takes no option(s) contacts"),
    (["--env", "ant-mbbl", "--contacts", "none"], "contacts must be one of gymnasium, brax"),
    (["--env", "ant-mbbl", "--n-frames", "0"], "n_frames must be a positive integer"),
])
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, extra, match):
  code, err = _run(["train", "--out", str(tmp_path / "x")] + extra, capsys)
  assert code == 2
  assert err.strip().count("\n") == 0 and match in err and "Traceback" not in err
  assert not (tmp_path / "x").exists()


def test_unknown_algorithm_exits_2(capsys):
  with pytest.raises(SystemExit) as exc:
    main(["train", "--algo", "sarsa"])
  assert exc.value.code == 2
  assert "invalid choice: 'sarsa'" in capsys.readouterr().err


def test_non_empty_out_is_never_overwritten(tmp_path, capsys):
  out = tmp_path / "busy"
  out.mkdir()
  (out / "precious.txt").write_text("keep me")
  code, err = _run(["train", "--out", str(out)] + TINY, capsys)
  assert code == 2 and "not empty" in err and "--resume" in err
  assert (out / "precious.txt").read_text() == "keep me"
  assert sorted(os.listdir(out)) == ["precious.txt"]


def test_unwritable_out(tmp_path, capsys):
  blocker = tmp_path / "file"
  blocker.write_text("")
  code, err = _run(["train", "--out", str(blocker / "sub")] + TINY, capsys)
  assert code == 2 and "cannot write to --out" in err


def test_corrupt_checkpoint_on_resume(tmp_path, capsys):
  out = tmp_path / "run"
  assert _run(["train", "--trials", "1", "--out", str(out)] + TINY, capsys)[0] == 0
  before = (out / "metrics.jsonl").read_text()
  (out / "checkpoint.msgpack").write_bytes(b"\x93garbage")
  code, err = _run(["train", "--resume", str(out), "--trials", "2"], capsys)
  assert code == 2 and "checkpoint" in err and "Traceback" not in err
  assert (out / "metrics.jsonl").read_text() == before


def test_resume_refuses_changed_options(tmp_path, capsys):
  code, err = _run(["train", "--resume", str(tmp_path), "--horizon", "3"], capsys)
  assert code == 2 and "cannot change on --resume" in err
  code, err = _run(["train", "--resume", str(tmp_path), "--obs-delay", "1"], capsys)
  assert code == 2 and "--obs-delay cannot change on --resume" in err
  code, err = _run(["train", "--resume", str(tmp_path), "--contacts", "brax"], capsys)
  assert code == 2 and "--contacts cannot change on --resume" in err


def test_task_options_reach_the_config_and_old_mjx_configs_are_refused(tmp_path, capsys):
  """--contacts / --n-frames end up in the run's env_options; resuming an MJX run whose
  config.json predates recorded task options stops with what to add, touching nothing."""
  from dats_jax.cli import build_parser
  from dats_jax.cli.train import resolve_config
  args = build_parser().parse_args(["train", "--env", "walker2d-mbbl", "--contacts", "brax",
                                    "--n-frames", "2"])
  config = resolve_config(args, "dats", 1)
  assert config.env_options == {"contacts": "brax", "n_frames": 2, "solver": "converged"}
  args = build_parser().parse_args(["train", "--env", "walker2d-mbbl"])
  assert resolve_config(args, "dats", 1).env_options["contacts"] == "gymnasium"
  legacy = config.to_dict()
  del legacy["env_options"]
  (tmp_path / "config.json").write_text(json.dumps(legacy))
  code, err = _run(["train", "--resume", str(tmp_path)], capsys)
  assert code == 2 and "predates recorded task options" in err and '"contacts"' in err
  assert sorted(os.listdir(tmp_path)) == ["config.json"]


def test_planner_chunks_flag_reaches_the_planner_config():
  """--planner-chunks halves sets PlannerConfig.half_chunks, staggered half_chunks and stagger;
  whole is the default; another word, or halves with a kernel that lacks the option, is a
  usage error."""
  from dats_jax.cli import build_parser
  from dats_jax.cli.train import UsageError, resolve_config
  rollout = ["train", "--planner-kernel", "wgmma-rollout", "--planner-dtype", "bfloat16",
             "--propagation", "tsinf", "--particles", "20"]
  parse = lambda extra: build_parser().parse_args(rollout + extra)
  halves = resolve_config(parse(["--planner-chunks", "halves"]), "dats", 1).planner
  assert halves.half_chunks and not halves.stagger
  staggered = resolve_config(parse(["--planner-chunks", "staggered"]), "dats", 1).planner
  assert staggered.half_chunks and staggered.stagger is True
  piped = resolve_config(parse(["--planner-chunks", "pipelined"]), "dats", 1).planner
  assert piped.half_chunks and piped.stagger == "across"
  assert not resolve_config(parse(["--planner-chunks", "whole"]), "dats", 1).planner.half_chunks
  assert not resolve_config(parse([]), "dats", 1).planner.half_chunks
  with pytest.raises(UsageError, match="--planner-chunks takes whole, halves, staggered or pipelined"):
    resolve_config(parse(["--planner-chunks", "half"]), "dats", 1)
  with pytest.raises(UsageError, match="half_chunks is an option"):
    resolve_config(parse(["--planner-chunks", "halves", "--planner-activations", "registers"]),
                   "dats", 1)
  # Whether the compute warp groups take turns (None: the kernel's choice).
  assert resolve_config(parse([]), "dats", 1).planner.turns is None
  fp8 = ["--planner-dtype", "float8_e4m3fn", "--planner-paired-draws"]
  assert resolve_config(parse(fp8 + ["on"]), "dats", 1).planner.paired_draws is True
  assert resolve_config(parse(fp8 + ["off"]), "dats", 1).planner.paired_draws is False
  live = ["--planner-dtype", "float8_e4m3fn", "--planner-live-units", "on"]
  assert resolve_config(parse(live), "dats", 1).planner.live_units is True
  assert resolve_config(parse(["--planner-turns", "on"]), "dats", 1).planner.turns is True
  assert resolve_config(parse(["--planner-turns", "off"]), "dats", 1).planner.turns is False
  with pytest.raises(UsageError, match="--planner-turns takes on or off"):
    resolve_config(parse(["--planner-turns", "yes"]), "dats", 1)
  # Where the noise is drawn, and CEM iterations per device-loop step.
  assert resolve_config(parse([]), "dats", 1).planner.draws is None          # the kernel's
  assert resolve_config(parse(["--planner-draws", "xla"]), "dats", 1).planner.draws == "xla"
  assert resolve_config(parse(["--planner-draws", "kernel-early"]), "dats",
                        1).planner.draws == "kernel-early"
  assert resolve_config(parse(["--planner-cem-unroll", "5"]), "dats", 1).planner.cem_unroll == 5
  with pytest.raises(UsageError, match="draws must be one of kernel, xla, kernel-early"):
    resolve_config(parse(["--planner-draws", "numpy"]), "dats", 1)
  with pytest.raises(UsageError, match="unroll must be >= 1"):
    resolve_config(parse(["--planner-cem-unroll", "0"]), "dats", 1)
  narrow = resolve_config(parse(["--planner-hidden-multiple", "16"]), "dats", 1).planner
  assert narrow.hidden_multiple == 16 and narrow.half_chunks is None
  with pytest.raises(UsageError, match="hidden_multiple must be 64 or 16"):
    resolve_config(parse(["--planner-hidden-multiple", "32"]), "dats", 1)
  with pytest.raises(UsageError, match="hidden_multiple=16 is an option"):
    resolve_config(parse(["--planner-hidden-multiple", "16", "--planner-chunks", "staggered"]),
                   "dats", 1)


def test_plot_and_version(tmp_path, capsys, monkeypatch):
  out = tmp_path / "run"
  assert _run(["train", "--trials", "1", "--out", str(out)] + TINY, capsys)[0] == 0
  assert _run(["plot", str(out), str(out), "--out", str(tmp_path / "c.png")], capsys)[0] == 0
  assert (tmp_path / "c.png").stat().st_size > 1000
  assert _run(["plot", str(tmp_path / "nothing")], capsys)[0] == 2
  import matplotlib.pyplot as plt
  figs = []
  monkeypatch.setattr(plt, "close", figs.append)   # keep the figure to look at its lines
  assert _run(["plot", str(out), "--reference", "zero actions=188.4", "--reference", "b=c=-2",
               "--out", str(tmp_path / "r.png")], capsys)[0] == 0
  levels = {ln.get_label(): ln.get_ydata()[0] for ln in figs[0].axes[0].lines
            if ln.get_linestyle() == "--"}
  assert levels == {"zero actions (188.4)": 188.4, "b=c (-2)": -2.0}
  for bad in ("188.4", "=3", "zero=high"):
    with pytest.raises(SystemExit):
      main(["plot", str(out), "--reference", bad])
    assert "LABEL=RETURN" in capsys.readouterr().err
  with pytest.raises(SystemExit) as exc:
    main(["--version"])
  assert exc.value.code == 0 and "dats-jax" in capsys.readouterr().out


def test_transfer_command_writes_matrix_and_resumes_after_interruption(tmp_path, capsys,
                                                                        monkeypatch):
  args = ["transfer", "--train-delays", "1", "2", "--test-delays", "1", "3", "--trials", "1",
          "--baselines", "rtac", "--test-horizon", "6"] + TINY
  code, err = _run(args + ["--out", str(tmp_path / "a")], capsys)
  assert code == 0, err
  result = json.loads((tmp_path / "a" / "transfer.json").read_text())
  assert np.shape(result["mean"]) == (2, 2) and len(result["baselines"]["rtac"]["mean"]) == 2
  seeds = result["seeds"]
  assert np.shape(result["returns"]) == (2, 2, seeds)
  rtac = result["baselines"]["rtac"]
  assert np.shape(rtac["returns"]) == (2, seeds)
  np.testing.assert_allclose(np.mean(rtac["returns"], 1), rtac["mean"], rtol=1e-5)
  assert (tmp_path / "a" / "transfer.png").exists() and (tmp_path / "a" / "transfer.csv").exists()
  train = json.loads((tmp_path / "a" / "train" / "config.json").read_text())
  assert train["delays"] == [1, 2] and train["max_delay"] == 3
  assert train["planner"]["horizon"] == 5 and result["test_horizon"] == 6
  assert (tmp_path / "a" / "baselines" / "rtac-d3" / "summary.csv").exists()
  # Interrupted during the DATS sweep's second trial: --resume finishes the same table.
  real = _interrupt_second_trial(monkeypatch)
  code, err = _run(args + ["--out", str(tmp_path / "b")], capsys)
  assert code == 130 and "--resume" in err and not (tmp_path / "b" / "transfer.json").exists()
  code, err = _run(["transfer", "--models", str(tmp_path / "b"), "--out", str(tmp_path / "m")],
                   capsys)
  assert code == 2 and "stopped after trial 0 of 1" in err and "--resume" in err
  sweep_trials = []

  def counted(self, state, delay=None):
    sweep_trials.extend([state.trial] if self.config.delays else [])
    return real(self, state, delay)

  monkeypatch.setattr(trainer.Experiment, "run_trial", counted)
  code, err = _run(["transfer", "--resume", str(tmp_path / "b")], capsys)
  assert code == 0, err
  assert sweep_trials == [1]   # trial 0 came from the checkpoint
  again = json.loads((tmp_path / "b" / "transfer.json").read_text())
  assert again["mean"] == result["mean"] and again["baselines"] == result["baselines"]
  sweep_trials.clear()   # a finished table: --resume trains nothing and evaluates it again
  code, err = _run(["transfer", "--resume", str(tmp_path / "b")], capsys)
  assert code == 0, err
  assert sweep_trials == []
  assert json.loads((tmp_path / "b" / "transfer.json").read_text())["returns"] == again["returns"]
  code, err = _run(["transfer", "--resume", str(tmp_path / "b"), "--test-delays", "4"], capsys)
  assert code == 2 and "--test-delays cannot change on --resume" in err
  code, err = _run(["transfer", "--resume", str(tmp_path / "b"), "--test-horizon", "9"], capsys)
  assert code == 2 and "--test-horizon cannot change on --resume" in err
  code, err = _run(["transfer", "--resume", str(tmp_path)], capsys)
  assert code == 2 and "not a transfer folder" in err
  # `table` of one folder writes the same table; of two with the same --seed, refuses.
  code, err = _run(["table", str(tmp_path / "a"), "--out", str(tmp_path / "t")], capsys)
  assert code == 0, err
  assert ((tmp_path / "t" / "transfer.csv").read_text()
          == (tmp_path / "a" / "transfer.csv").read_text())
  code, err = _run(["table", str(tmp_path / "a"), str(tmp_path / "b"), "--out",
                    str(tmp_path / "u")], capsys)
  assert code == 2 and "share --seed 0" in err
  # --models: a's trained models plan again without training; the same settings give a's table,
  # another horizon another plan, and each delay's row is that delay's whatever comes with it.
  sweep_trials.clear()
  replan = ["transfer", "--models", str(tmp_path / "a"), "--out"]
  code, err = _run(replan + [str(tmp_path / "m")], capsys)
  assert code == 0, err
  assert sweep_trials == []
  same = json.loads((tmp_path / "m" / "transfer.json").read_text())
  assert same["returns"] == result["returns"] and same["models_from"] == str(tmp_path / "a")
  assert same["baselines"] == {} and same["test_horizon"] == 6
  code, err = _run(replan + [str(tmp_path / "m3"), "--test-delays", "3"], capsys)
  assert code == 0, err
  assert json.loads((tmp_path / "m3" / "transfer.json").read_text())["returns"] == [
      result["returns"][1]]
  code, err = _run(replan + [str(tmp_path / "h"), "--test-delays", "3", "2", "--test-horizon",
                             "8"], capsys)
  assert code == 0, err
  longer = json.loads((tmp_path / "h" / "transfer.json").read_text())
  assert longer["test_delays"] == [3, 2] and longer["test_horizon"] == 8
  assert np.shape(longer["returns"]) == (2, 2, seeds)
  assert longer["returns"][0] != result["returns"][1]
  assert json.loads((tmp_path / "h" / "transfer_args.json").read_text())["test_horizon"] == 8
  for extra, match in ((["--test-delays", "4"], "pending buffer of 3 steps"),
                       (["--test-delays", "3", "--test-horizon", "3"], "counts the 3 pending"),
                       (["--trials", "5"], "--trials cannot be given with --models"),
                       (["--baselines", "rtac"], "--baselines cannot be given with --models")):
    code, err = _run(replan + [str(tmp_path / "x")] + extra, capsys)
    assert code == 2 and match in err and "Traceback" not in err, err
  code, err = _run(["transfer", "--models", str(tmp_path), "--out", str(tmp_path / "x")], capsys)
  assert code == 2 and "not a transfer folder" in err
  code, err = _run(["transfer", "--resume", str(tmp_path / "h")], capsys)
  assert code == 2 and "nothing to resume" in err
  code, err = _run(["transfer", "--models", str(tmp_path / "h"), "--out", str(tmp_path / "x")],
                   capsys)
  assert code == 2 and f"use --models {tmp_path / 'a'}" in err
  code, err = _run(["table", str(tmp_path / "m"), "--out", str(tmp_path / "mt")], capsys)
  assert code == 0, err   # a re-planned table pools like any other
  pooled = json.loads((tmp_path / "mt" / "transfer.json").read_text())
  assert pooled["returns"] == result["returns"] and pooled["pooled_from"][0]["seed"] == 0


@pytest.mark.slow
def test_dats_learns_pendulum_with_action_and_observation_delay(tmp_path):
  """DATS with a total lag of 2 (action delay 1, observations 1 step late) beats uniform random
  actions (its own trial 0) by at least 400.

  Uniform random actions score about -900..-1200 on pendulum; a learnt swing-up about -150..-400.
  Runs the installed CLI in a subprocess, with XLA's default optimisation (fast to run).
  """
  out = tmp_path / "learn"
  env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
  cmd = [sys.executable, "-m", "dats_jax.cli", "train", "--env", "pendulum", "--delay", "1",
         "--obs-delay", "1", "--trials", "6", "--seeds", "2", "--population", "80", "--elites", "8",
         "--horizon", "20", "--out", str(out)]
  proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900)
  assert proc.returncode == 0, proc.stderr
  rows = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
  random_return = rows[0]["eval/return_mean"]
  best_late = max(r["eval/return_mean"] for r in rows[-2:])
  assert best_late > random_return + 400, [r["eval/return_mean"] for r in rows]


def test_importing_the_trainer_prints_nothing():
  """mujoco.mjx prints a Warp notice on import; our imports keep stdout clean (JSON goes there)."""
  out = subprocess.run([sys.executable, "-c", "import dats_jax.trainer, dats_jax.cli"],
                       capture_output=True, text=True, check=True)
  assert out.stdout == ""


@pytest.mark.parametrize("which, key", [("profile", "wall_ms_per_call"),
                                        ("model", "samples_per_s"),
                                        ("env", "env_steps_per_s")])
def test_bench_writes_json_with_environment(tmp_path, capsys, which, key):
  out = tmp_path / f"{which}.json"
  assert _run(["bench", which, "--small", "--out", str(out)], capsys)[0] == 0
  record = json.loads(out.read_text())
  assert record["benchmark"] == which
  assert {"device", "host_cpu", "jax", "commit", "xla_flags", "date"} <= set(record["environment"])
  assert record["environment"]["dats_jax"] == dats_jax.__version__  # installed or not
  assert all(r[key] > 0 for r in record["results"]) and record["results"]
  if which == "env":  # every case stepped its tasks and kept the state finite
    assert [r["num_envs"] for r in record["results"]] == [1, 10]
    assert all(r["finite"] and r["obs_size"] == 3 for r in record["results"])


def test_plot_planner_draws_the_rows_that_ran(tmp_path):
  """benchmarks/plot_planner.py: one panel per problem/propagation, failed rows left out, a
  clear exit when nothing ran."""
  script = os.path.join(os.path.dirname(__file__), "..", "benchmarks", "plot_planner.py")
  env = {"device": "gpu:Test GPU"}
  rows = [dict(problem="walker2d", propagation="tsinf", kernel="fused-split",
               compute_dtype="bfloat16", block_rows=128, num_warps=8, ms_per_call=7.9,
               environment=env),
          dict(problem="pendulum", propagation="expectation", seeds=10, kernel="xla",
               compute_dtype="float32", ms_per_call=42.0, environment=env),
          dict(problem="walker2d", propagation="tsinf", kernel="rollout", error="boom")]
  src = tmp_path / "rows.jsonl"
  src.write_text("".join(json.dumps(r) + "\n" for r in rows))
  out = tmp_path / "p.png"
  subprocess.run([sys.executable, script, str(src), "--out", str(out)], check=True,
                 capture_output=True)
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
  bad = tmp_path / "bad.jsonl"
  bad.write_text(json.dumps(rows[2]) + "\n")
  res = subprocess.run([sys.executable, script, str(bad), "--out", str(tmp_path / "q.png")],
                       capture_output=True, text=True)
  assert res.returncode != 0 and "no successful rows" in res.stderr


@pytest.mark.parametrize("extra, match", [
    (["--test-delays", "1", "5"], "horizon (5) counts the 5 pending steps"),
    (["--test-delays", "1", "5", "--test-horizon", "0"], "test_horizon must be >= 1"),
    (["--train-delays", "1", "6", "--test-delays", "1", "--test-horizon", "9"],
     "counts the 6 pending steps"),
])
def test_transfer_rejects_a_horizon_that_leaves_nothing_to_plan(tmp_path, capsys, extra, match):
  code, err = _run(["transfer", "--out", str(tmp_path / "x")] + TINY + extra, capsys)
  assert code == 2 and match in err and "Traceback" not in err
  assert not (tmp_path / "x").exists()



def _fake_run(folder, seed, returns, **config):
  """A run folder written by hand: config.json and metrics.jsonl, returns[trial][seed]."""
  folder.mkdir(parents=True)
  cfg = {"algo": "dats", "env": "pendulum", "delay": 1, "obs_delay": 0, "delays": None,
         "seed": seed, "seeds": len(returns[0]), "planner": {"horizon": 5}, **config}
  (folder / "config.json").write_text(json.dumps(cfg))
  (folder / "metrics.jsonl").write_text("".join(
      json.dumps({"trial": t, "train/env_steps": 10 * (t + 1), "eval/returns": r,
                  "eval/return_mean": float(np.mean(r)), "eval/return_std": float(np.std(r)),
                  "eval/random": t == 0}) + "\n" for t, r in enumerate(returns)))
  return str(folder)


def test_plot_pools_the_seeds_of_runs_that_differ_only_in_seed(tmp_path, capsys, monkeypatch):
  from dats_jax.cli import plots
  drawn = []
  monkeypatch.setattr(plots, "learning_curves", lambda runs, *a, **k: drawn.extend(runs))
  a = _fake_run(tmp_path / "a", 0, [[1.0, 2.0], [3.0, 5.0], [7.0, 9.0]])
  b = _fake_run(tmp_path / "b", 2, [[4.0, 6.0], [0.0, -4.0]])          # one trial fewer
  blind = _fake_run(tmp_path / "blind", 0, [[1.0], [2.0]], algo="pets-blind")
  assert _run(["plot", a, blind, b, "--pool-seeds", "--out", str(tmp_path / "c.png")],
              capsys)[0] == 0
  assert [label for label, _ in drawn] == ["dats (n=1), 4 seeds", "pets-blind (n=1)"]
  rows = drawn[0][1]
  assert [r["eval/returns"] for r in rows] == [[1, 2, 4, 6], [3, 5, 0, -4]]
  assert [r["train/env_steps"] for r in rows] == [10, 20]
  assert rows[1]["eval/return_mean"] == 1.0 and rows[1]["eval/return_std"] == pytest.approx(
      np.std([3, 5, 0, -4]))
  assert rows[0]["eval/random"] and not rows[1]["eval/random"]
  drawn.clear()
  assert _run(["plot", a, b, "--out", str(tmp_path / "c.png")], capsys)[0] == 0
  assert [label for label, _ in drawn] == ["dats (n=1)", "dats (n=1)"]   # not pooled unasked
  same = _fake_run(tmp_path / "same", 0, [[1.0], [2.0]])
  code, err = _run(["plot", a, same, "--pool-seeds"], capsys)
  assert code == 2 and "share --seed 0" in err
  drawn.clear()   # a run with other settings is drawn apart, labelled by what differs
  other = _fake_run(tmp_path / "other", 4, [[1.0], [2.0]], planner={"horizon": 9})
  assert _run(["plot", a, b, other, "--pool-seeds", "--out", str(tmp_path / "c.png")],
              capsys)[0] == 0
  assert [label for label, _ in drawn] == ["dats (n=1, horizon=5), 4 seeds",
                                           "dats (n=1, horizon=9)"]
  assert [r["eval/returns"] for r in drawn[1][1]] == [[1.0], [2.0]]


def test_stats_quotes_window_means_against_a_hand_count(tmp_path, capsys):
  a = _fake_run(tmp_path / "a", 0, [[-5.0, -7.0], [-1.0, 2.0], [3.0, -4.0], [6.0, 8.0]])
  b = _fake_run(tmp_path / "b", 2, [[-6.0, -9.0], [-3.0, -2.0], [1.0, 5.0], [2.0, -1.0]])
  out = tmp_path / "s.json"
  code = main(["stats", a, b, "--pool-seeds", "--trials", "1-2", "3", "--json", str(out)])
  printed = capsys.readouterr().out
  assert code == 0
  [s] = json.loads(out.read_text())
  assert s["curve"] == "dats (n=1), 4 seeds" and s["seeds"] == 4 and s["last_trial"] == 3
  w12, w3 = s["windows"]
  # trials 1-2 per seed: (-1+3)/2, (2-4)/2, (-3+1)/2, (-2+5)/2
  assert w12["per_seed"] == [1.0, -1.0, -1.0, 1.5]
  assert w12["mean"] == pytest.approx(0.125) and w12["std"] == pytest.approx(
      np.std([1.0, -1.0, -1.0, 1.5]))
  assert (w12["episodes_above"], w12["episodes"]) == (4, 8)   # 3, 2, 1, 5
  assert w3["per_seed"] == [6.0, 8.0, 2.0, -1.0] and w3["episodes_above"] == 3
  assert s["final"] == {"trial": 3, "mean": 3.75, "std": pytest.approx(np.std([6, 8, 2, -1]))}
  assert s["first_trial_above"] == 2        # trial means: -1.0, 1.25, 3.75
  assert s["random"] == [-5.0, -7.0, -6.0, -9.0] and s["best"] == [6.0, 8.0, 2.0, 5.0]
  assert "| dats (n=1), 4 seeds | 4 | 0.1 ± 1.1 (1.0, -1.0, -1.0, 1.5) |" in printed
  assert "| 3 of 4 | 2 |" in printed
  main(["stats", a, "--above", "10"])       # default: the last 10 trials, here 1-3
  printed = capsys.readouterr().out
  assert "| dats (n=1) | 2 | 2.3 ± 0.3 (2.7, 2.0) | 7.0 ± 1.0 (trial 3) | 0 of 6 | never |" \
      in printed   # seed 0: (-1 + 3 + 6) / 3, seed 1: (2 - 4 + 8) / 3
  for bad, match in ((["--trials", "2-9"], "runs past the last trial (3)"),
                     (["--trials", "x"], "FIRST-LAST"), (["--trials", "3-1"], "run forward")):
    code, err = _run(["stats", a] + bad, capsys)
    assert code == 2 and match in err and "Traceback" not in err


def test_distinguish_labels_names_what_differs():
  from dats_jax.cli.pooling import distinguish_labels, pool_seeds
  cfg = {"algo": "dats", "seed": 0, "seeds": 2, "trials": 50,
         "planner": {"horizon": 23, "kernel": "xla"}, "sac": {"kernel": "x"}}
  curves = [("dats (n=16)", cfg, []), ("dats (n=16)", {**cfg, "seed": 2}, []),
            ("dats (n=16)", {**cfg, "planner": {"horizon": 31, "kernel": "xla"}}, []),
            ("pets (n=0)", {**cfg, "trials": 80}, [])]
  labels = [label for label, _, _ in distinguish_labels(curves)]
  assert labels == ["dats (n=16, horizon=23)"] * 2 + ["dats (n=16, horizon=31)", "pets (n=0)"]
  as_tuples = {**cfg, "seed": 4, "hidden": (64, (1, 2))}   # a sweep's TrainConfig.to_dict()
  same = [("x", {**cfg, "hidden": [64, [1, 2]]}, []), ("x", as_tuples, [])]
  assert [label for label, _, _ in distinguish_labels(same)] == ["x", "x"]
  assert len(pool_seeds(distinguish_labels(same))[0][2]) == 0   # pooled, not refused
  with pytest.raises(Exception, match="share --seed 0"):   # still pooled only by the seeds
    pool_seeds(distinguish_labels(curves[:3] + [("dats (n=16)", {**cfg, "seed": 0}, [])]))
  many = [("x", cfg, []), ("x", {**cfg, "trials": 9, "seeds": 1,
                                 "planner": {"horizon": 1, "kernel": "k"},
                                 "sac": {"kernel": "y"}, "new": 1}, [])]
  assert [label for label, _, _ in distinguish_labels(many)] == [
      "x (new=None, horizon=23, planner.kernel=xla, +2 more)",
      "x (new=1, horizon=1, planner.kernel=k, +2 more)"]


def _fake_table(folder, seed, returns, rtac, **config):
  """A transfer folder written by hand: returns[n][i][seed] at test delays 0 and 2, train delays
  1 and 2; rtac[n] the baseline's per-seed returns (None at n = 0, where it is undefined)."""
  (folder / "train").mkdir(parents=True)
  cfg = {"algo": "dats", "env": "pendulum", "delays": [1, 2], "seed": seed,
         "seeds": len(returns[0][0]), "planner": {"horizon": 5}, **config}
  (folder / "train" / "config.json").write_text(json.dumps(cfg))
  (folder / "transfer_args.json").write_text(json.dumps(
      {"train_delays": [1, 2], "test_delays": [0, 2], "baselines": ["rtac"], "preset": None,
       "test_horizon": None}))
  stats = lambda f: [[f(c) for c in row] for row in returns]   # noqa: E731
  (folder / "transfer.json").write_text(json.dumps(
      {"train_delays": [1, 2], "test_delays": [0, 2], "test_horizon": 5,
       "mean": stats(np.mean), "std": stats(np.std), "returns": returns,
       "transitions_per_model": 40, "env": "pendulum", "preset": None, "seeds": cfg["seeds"],
       "baselines": {"rtac": {"mean": [None if r is None else np.mean(r) for r in rtac],
                              "std": [None if r is None else np.std(r) for r in rtac],
                              "returns": rtac}}}))
  return str(folder)


def test_table_pools_transfer_folders_that_differ_only_in_seed(tmp_path, capsys):
  a = _fake_table(tmp_path / "a", 0, [[[1.0, 2.0], [3.0, 4.0]], [[5.0, 6.0], [7.0, 8.0]]],
                  [None, [10.0, 20.0]])
  b = _fake_table(tmp_path / "b", 2, [[[0.0], [-4.0]], [[9.0], [1.0]]], [None, [-30.0]])
  old = json.loads((tmp_path / "b" / "transfer.json").read_text())
  del old["test_horizon"]   # a table written before it was recorded: not compared
  (tmp_path / "b" / "transfer.json").write_text(json.dumps(old))
  code, err = _run(["table", a, b, "--out", str(tmp_path / "ab")], capsys)
  assert code == 0, err
  assert "3 seeds" in err
  t = json.loads((tmp_path / "ab" / "transfer.json").read_text())
  assert t["returns"] == [[[1, 2, 0], [3, 4, -4]], [[5, 6, 9], [7, 8, 1]]] and t["seeds"] == 3
  assert t["test_horizon"] == 5
  np.testing.assert_allclose(t["mean"], [[1, 1], [20 / 3, 16 / 3]])
  np.testing.assert_allclose(t["std"][0], [np.std([1, 2, 0]), np.std([3, 4, -4])])
  assert t["baselines"]["rtac"]["mean"] == [None, 0.0]
  assert t["baselines"]["rtac"]["returns"] == [None, [10, 20, -30]]
  assert [p["seed"] for p in t["pooled_from"]] == [0, 2]
  csv_rows = (tmp_path / "ab" / "transfer.csv").read_text().splitlines()
  assert csv_rows[1] == "0,1.00 ± 0.82,1.00 ± 3.56,n/a"
  assert (tmp_path / "ab" / "transfer.png").exists()
  code, err = _run(["table", a, b, "--out", str(tmp_path / "ab")], capsys)
  assert code == 2 and "not empty" in err and "--resume" not in err
  other = _fake_table(tmp_path / "c", 4, [[[0.0], [0.0]], [[0.0], [0.0]]], [None, [0.0]],
                      planner={"horizon": 9})
  code, err = _run(["table", a, other, "--out", str(tmp_path / "ac")], capsys)
  assert code == 2 and "differ in planner" in err
  old["test_horizon"] = 9
  (tmp_path / "b" / "transfer.json").write_text(json.dumps(old))
  code, err = _run(["table", a, b, "--out", str(tmp_path / "ae")], capsys)
  assert code == 2 and "differ in test_horizon" in err
  code, err = _run(["table", a, str(tmp_path), "--out", str(tmp_path / "ad")], capsys)
  assert code == 2 and "not a finished transfer folder" in err


def test_envs_lists_each_tasks_options(capsys):
  assert main(["envs"]) == 0
  lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
  assert lines["pendulum"].split() == ["pendulum", "jax"]
  assert "--contacts {gymnasium,brax} (default gymnasium)" in lines["ant-mbbl"]
  assert "--solver {converged,brax} (default converged)" in lines["ant-mbbl"]
  assert "--n-frames N (default 5)" in lines["ant-mbbl"]
  assert "--n-frames N (default 2)" in lines["reacher"]


def test_plot_reads_an_mjx_sweep_from_before_task_options(tmp_path, capsys):
  """Old results stay readable: a Walker2d sweep's config.json without env_options plots."""
  old = Path(__file__).parent.parent / "experiments/results/fig5_walker2d-mbbl_dats_quick_cpu"
  run = tmp_path / "sweep"
  run.mkdir()
  for name in ("config.json", "metrics.jsonl"):
    (run / name).write_text((old / "dats-sweep" / name).read_text())
  assert "env_options" not in json.loads((run / "config.json").read_text())
  code, err = _run(["plot", str(run), "--out", str(tmp_path / "p.png")], capsys)
  assert code == 0 and (tmp_path / "p.png").stat().st_size > 0, err


def _experiment_script(name: str):
  """experiments/NAME.py as a module (the scripts are not part of the package)."""
  import importlib.util
  spec = importlib.util.spec_from_file_location(
      name, Path(__file__).parent.parent / "experiments" / f"{name}.py")
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


def test_prefix_returns_recomputes_the_logged_returns(tmp_path, capsys):
  """experiments/prefix_returns.py: the whole-episode sums of the rewards it recomputes from the
  buffer are the returns the run logged, per run of a delay sweep; the prefix is their start."""
  mod = _experiment_script("prefix_returns")
  out = tmp_path / "run"
  assert _run(["train", "--delays", "1", "2", "--trials", "1", "--out", str(out)] + TINY,
              capsys)[0] == 0
  assert mod.main([str(out), "--steps", "7"]) == 0
  assert (out / "prefix_returns.png").stat().st_size > 0
  rows = list(csv.DictReader(open(out / "prefix_returns.csv")))
  logged = [json.loads(x)["eval/returns"] for x in (out / "metrics.jsonl").read_text().splitlines()]
  assert len(rows) == 2 * 2 and [int(r["delay"]) for r in rows] == [1, 1, 2, 2]
  r, _ = mod.prefix_returns(out, 7)
  for row in rows:
    run, t = int(row["run"]), int(row["trial"])
    assert float(row["return"]) == pytest.approx(logged[t][run], abs=0.02)
    assert float(row["first_7"]) == pytest.approx(float(r[run, t, :7].sum()), abs=0.02)
  with pytest.raises(SystemExit, match="--steps must be in"):
    mod.main([str(out), "--steps", "21"])
  with pytest.raises(SystemExit, match="does not divide"):
    mod.main([str(out), "--steps", "7", "--segments"])
  assert mod.main([str(out), "--steps", "5", "--segments", "--falls", "--window", "3",
                   "--fallen", "-0.5"]) == 0
  rows = list(csv.DictReader(open(out / "prefix_returns.csv")))
  for row in rows:
    segs = [float(row[f"seg_{i}"]) for i in range(4)]
    assert segs[0] == float(row["first_5"])
    assert sum(segs) == pytest.approx(float(row["return"]), abs=0.05)
    fall = mod.first_below(r[int(row["run"]), int(row["trial"])], 3, -0.5)
    assert int(row["fall"]) == (-1 if fall is None else fall)


def test_replan_horizon_repeats_the_last_trial_and_finds_the_fall(tmp_path, capsys):
  """experiments/replan_horizon.py: with the run's own horizon and the last trial's keys it
  plans that trial again (the checkpoint's models are the ones it planned with); the fall step
  is the first window whose mean is below the level, as a Python loop finds it."""
  mod = _experiment_script("replan_horizon")
  out = tmp_path / "run"
  assert _run(["train", "--delay", "1", "--trials", "1", "--seeds", "2", "--out", str(out)]
              + TINY, capsys)[0] == 0
  cfg = trainer.TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
  exp = trainer.make_experiment(cfg)
  state = exp.load_checkpoint(out / "checkpoint.msgpack")
  keys = exp._trial_keys(state, state.trial - 1)[1]
  _, _, res = mod.replan(out, [5, 3], keys=keys)   # 5: the TINY horizon
  logged = json.loads((out / "metrics.jsonl").read_text().splitlines()[-1])["eval/returns"]
  np.testing.assert_allclose(res[5][0], logged, atol=1e-3)
  assert not np.allclose(res[3][0], logged, atol=1e-3)
  rng = np.random.default_rng(0)
  for _ in range(20):
    r = rng.normal(size=30)
    loop = next((s for s in range(26) if r[s:s + 5].mean() < -0.5), None)
    assert mod.first_below(r, 5, -0.5) == loop
  assert mod.main([str(out), "--horizons", "4", "--out", str(tmp_path / "r.json")]) == 0
  rows = json.loads((tmp_path / "r.json").read_text())["rows"]
  assert rows[0]["horizon"] == 4 and len(rows[0]["returns"]) == 2


def _tiny_trained_run(tmp_path, capsys, trials: int):
  """(folder, config, experiment, state) of a TINY DATS run at n = 1 after ``trials`` trials."""
  out = tmp_path / "run"
  assert _run(["train", "--delay", "1", "--trials", str(trials), "--out", str(out)] + TINY,
              capsys)[0] == 0
  cfg = trainer.TrainConfig.from_dict(json.loads((out / "config.json").read_text()))
  exp = trainer.make_experiment(cfg)
  return out, cfg, exp, exp.load_checkpoint(out / "checkpoint.msgpack")


def test_model_error_rolls_the_last_models_open_loop(tmp_path, capsys):
  """experiments/model_error.py: the k-step error from each start is the ensemble expectation
  rolled k steps through the executed actions (as a Python loop over starts does), compared
  with where the plant went; the phases split at the fall."""
  mod = _experiment_script("model_error")
  out, cfg, exp, state = _tiny_trained_run(tmp_path, capsys, trials=1)
  ms = jax.tree_util.tree_map(lambda x: x[0], state.model)
  b, T = state.buffer, exp.T
  obs, act, nxt = (np.asarray(a[0, T:2 * T]) for a in (b.obs, b.action, b.next_obs))
  scale = np.asarray(np.std(np.asarray(b.next_obs[0, :2 * T]), axis=0)) + 1e-6
  runs = mod.last_trial_errors(out, [1, 3], window=3, fallen=-0.5, per_dim=True)
  for k in (1, 3):
    loop = []
    for s in range(T - k + 1):
      o = obs[s:s + 1]
      for j in range(k):
        o = exp.model.predict(None, ms, o, act[s + j:s + j + 1], mode="expectation")
      loop.append(np.abs(np.asarray(o)[0] - nxt[s + k - 1]) / scale)
    np.testing.assert_allclose(runs[0]["errors"][k], np.mean(loop, axis=1), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(runs[0]["per_dim"][k], np.mean(loop, axis=0), rtol=1e-4,
                               atol=1e-6)
  assert not np.allclose(runs[0]["errors"][1][:T - 2], runs[0]["errors"][3])
  p = mod.phase_means(np.arange(300.0), 200, 1)
  assert p == {"walking": np.arange(20, 149).mean(), "before_fall": np.arange(149, 199).mean(),
               "after_fall": np.arange(200, 300).mean()}
  assert mod.main([str(out), "--k", "2", "--per-dim", "--out", str(tmp_path / "e.json")]) == 0
  row = json.loads((tmp_path / "e.json").read_text())["rows"][0]
  assert row["delay"] == 1 and len(row["per_dim"]["2"]) == exp.task.observation_size
  assert (out / "model_error.png").stat().st_size > 0


def test_model_capacity_replays_the_runs_fit_and_refits_others(tmp_path, capsys):
  """experiments/model_capacity.py: replaying the run's own fit (same keys, buffer cut after
  each trial) gives the checkpoint's models exactly, so its errors are model_error.py's; another
  ensemble is fitted on the same data and predicts differently."""
  mod = _experiment_script("model_capacity")
  model_error = _experiment_script("model_error")
  out, cfg, exp, state = _tiny_trained_run(tmp_path, capsys, trials=2)
  _, ms = mod.replay_fit(exp, state, cfg.ensemble, state.trial)
  for a, b in zip(jax.tree_util.tree_leaves(ms), jax.tree_util.tree_leaves(state.model)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  _, one = mod.replay_fit(exp, state, cfg.ensemble, state.trial - 1)   # one fit fewer
  assert not np.allclose(one.params["layer_0"]["kernel"], state.model.params["layer_0"]["kernel"])
  res = mod.capacity_errors(out, ["run", "quick", "run@2", "run@3"], [1, 2], window=3,
                            fallen=-0.5)
  # NAME@EPOCHS: the run's own epochs (TINY's 2) replay it exactly, one more epoch does not
  for a, b in zip(jax.tree_util.tree_leaves(res["ensembles"]["run@2"]["state"]),
                  jax.tree_util.tree_leaves(state.model)):
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
  assert res["ensembles"]["run@3"]["epochs"] == 3
  assert not np.allclose(res["ensembles"]["run@3"]["errors"][0][1], res["ensembles"]["run"]
                         ["errors"][0][1])
  for bad in ("run@0", "run@x", "big", "paper@"):
    with pytest.raises(SystemExit, match="--ensembles"):
      mod.ensemble_config(bad, cfg)
  ref = model_error.last_trial_errors(out, [1, 2], window=3, fallen=-0.5)
  for k in (1, 2):
    np.testing.assert_allclose(res["ensembles"]["run"]["errors"][0][k], ref[0]["errors"][k],
                               rtol=1e-5)
    assert not np.allclose(res["ensembles"]["quick"]["errors"][0][k], ref[0]["errors"][k])
  assert res["ensembles"]["quick"]["hidden"] == [64, 64, 64]
  # --replan with the run's ensemble is replan_horizon.py's episode at the run's own horizon
  returns, _, _ = mod.replan(out, cfg.ensemble, state.model, seed=3)
  _, _, ref_replan = _experiment_script("replan_horizon").replan(out, [cfg.planner.horizon], 3)
  np.testing.assert_allclose(returns, ref_replan[cfg.planner.horizon][0], rtol=1e-5)
  other, _, _ = mod.replan(out, cfg.ensemble, state.model, seed=3, horizon=3)
  _, _, ref_other = _experiment_script("replan_horizon").replan(out, [3], 3)
  np.testing.assert_allclose(other, ref_other[3][0], rtol=1e-5)
  assert not np.allclose(other, returns)
  assert mod.main([str(out), "--ensembles", "run", "--k", "2", "--window", "3", "--replan",
                   "--seed", "3", "--out", str(tmp_path / "c.json")]) == 0
  assert "difference from the checkpoint's 0.00e+00" in capsys.readouterr().out
  written = json.loads((tmp_path / "c.json").read_text())
  assert written["rows"][0]["ensemble"] == "run"
  np.testing.assert_allclose(written["replan"][0]["returns"], returns, rtol=1e-5)
  assert (out / "model_capacity.png").stat().st_size > 0


def test_oracle_horizon_keeps_each_steps_reward_and_finds_the_fall(tmp_path, capsys):
  """experiments/oracle_horizon.py: the per-step rewards sum to the planner's returns (the
  summed episode function, same keys), and --falls is the first step whose window mean is
  below the level (a Python loop over windows)."""
  from dats_jax.planning import PlannerConfig, make_true_model_episodes
  mod = _experiment_script("oracle_horizon")
  out = tmp_path / "o.json"
  mod.main(["--env", "pendulum", "--delays", "1", "--horizons", "4", "--population", "10",
            "--iterations", "1", "--episodes", "2", "--steps", "12", "--seed", "5", "--falls",
            "--window", "3", "--fallen", "-4", "--out", str(out), "--obs-out",
            str(tmp_path / "o.npz")])
  assert "fall steps (-1: none)" in capsys.readouterr().out
  doc = json.loads(out.read_text())
  row = doc["rows"][0]
  rewards = np.asarray(row["rewards"])
  assert rewards.shape == (2, 12) and doc["falls"] == {"window": 3, "fallen": -4.0}
  cfg = PlannerConfig(horizon=4, population=10, elites=1, iterations=1, particles=1,
                      propagation="expectation", horizon_includes_delay=True)
  summed = make_true_model_episodes(envs.make("pendulum"), cfg, max_delay=1, steps=12)
  ref = np.asarray(summed(jax.random.split(jax.random.key(5), 2), 1))
  np.testing.assert_allclose(row["returns"], ref, rtol=1e-5)
  np.testing.assert_allclose(rewards.sum(axis=1), ref, rtol=1e-4)
  for ep, fall in zip(rewards, row["falls"]):
    loop = next((s for s in range(12 - 2) if sum(ep[s:s + 3]) / 3 < -4), -1)
    assert fall == loop
  obs = np.load(tmp_path / "o.npz")["n1_h4"]  # the states reached: each differs from the last
  assert obs.shape == (2, 12, envs.make("pendulum").observation_size)
  assert np.all(np.abs(np.diff(obs, axis=1)).max(-1) > 0)


def test_oracle_horizon_keeps_the_rows_it_finished_when_interrupted(tmp_path, monkeypatch):
  """experiments/oracle_horizon.py rewrites --out and --obs-out after each row: interrupted in
  its second row, both hold the first; a --chunk that does not divide the steps is refused."""
  mod = _experiment_script("oracle_horizon")
  real, calls = mod.episode_rewards, []

  def second_interrupted(*a, **k):
    calls.append(a[1])
    if len(calls) == 2:
      raise KeyboardInterrupt
    return real(*a, **k)
  monkeypatch.setattr(mod, "episode_rewards", second_interrupted)
  argv = ["--env", "pendulum", "--delays", "1", "2", "--horizons", "4", "--population", "10",
          "--iterations", "1", "--episodes", "1", "--steps", "6", "--chunk", "3",
          "--out", str(tmp_path / "o.json"), "--obs-out", str(tmp_path / "o.npz")]
  with pytest.raises(KeyboardInterrupt):
    mod.main(argv)
  assert calls == [1, 2]
  rows = json.loads((tmp_path / "o.json").read_text())["rows"]
  assert [r["delay"] for r in rows] == [1] and len(rows[0]["rewards"][0]) == 6
  assert list(np.load(tmp_path / "o.npz")) == ["n1_h4"]
  with pytest.raises(SystemExit, match="does not divide the 6 steps"):
    mod.main(argv[:-4] + ["--chunk", "4"])
  assert mod.default_chunk(12) == 6 and mod.default_chunk(1000) == 10 and mod.default_chunk(7) == 7


def test_oracle_horizon_resumes_the_row_it_was_interrupted_in(tmp_path, monkeypatch):
  """experiments/oracle_horizon.py --resume: interrupted after the first chunk of its second
  row, it skips the finished row, continues the second from the saved chunk (not from step 0)
  and writes what an uninterrupted run writes; other settings are refused."""
  mod = _experiment_script("oracle_horizon")
  base = ["--env", "pendulum", "--delays", "1", "2", "--horizons", "4", "--population", "10",
          "--iterations", "1", "--episodes", "1", "--steps", "6", "--chunk", "3"]
  files = lambda d: ["--out", str(tmp_path / d / "o.json"),
                     "--obs-out", str(tmp_path / d / "o.npz")]
  mod.main(base + files("straight"))
  real_save, real_episodes, resumed, chunks = mod.save_partial, mod.episode_rewards, [], []

  def save_then_stop(path, row, fixed, done, leaves):
    real_save(path, row, fixed, done, leaves)
    if row == "n2_h4" and done == 3:
      raise KeyboardInterrupt
  monkeypatch.setattr(mod, "save_partial", save_then_stop)
  with pytest.raises(KeyboardInterrupt):
    mod.main(base + files("cut"))
  partial = tmp_path / "cut" / "o.json.partial.npz"
  assert partial.exists()
  monkeypatch.setattr(mod, "save_partial", real_save)

  def recorded(*a, **k):
    resumed.append((a[1], None if k["resume"] is None else k["resume"][0]))
    progress = a[9]
    return real_episodes(*a[:9], lambda done: (chunks.append(done), progress(done)), **k)
  monkeypatch.setattr(mod, "episode_rewards", recorded)
  with pytest.raises(SystemExit, match="population=10"):
    mod.main(base[:7] + ["--population", "12"] + base[9:] + files("cut") + ["--resume"])
  mod.main(base + files("cut") + ["--resume"])
  assert resumed == [(2, 3)]              # row n = 1 skipped, row n = 2 from step 3 ...
  assert chunks == [6]                    # ... where only its second chunk ran
  assert not partial.exists()
  got = json.loads((tmp_path / "cut" / "o.json").read_text())["rows"]
  want = json.loads((tmp_path / "straight" / "o.json").read_text())["rows"]
  assert [r["rewards"] for r in got] == [r["rewards"] for r in want]
  assert got[1]["resumed_after_step"] == 3 and "resumed_after_step" not in want[1]
  for key in ("n1_h4", "n2_h4"):
    np.testing.assert_array_equal(np.load(tmp_path / "cut" / "o.npz")[key],
                                  np.load(tmp_path / "straight" / "o.npz")[key])
  with pytest.raises(SystemExit, match="needs the --out"):
    mod.main(base + ["--resume"])


def test_plant_data_refits_with_the_plant_planners_transitions(tmp_path, capsys):
  """experiments/plant_data.py: the plant episodes are the task's own transitions; the control
  refit on the run's buffer alone is one more training call on that buffer, the plant rows
  (repeated R times) follow the run's rows and change the fit; the held-out error is the
  one-step error a direct prediction gives; interrupted after collecting, a second call reads
  the saved episodes instead of planning them again."""
  mod = _experiment_script("plant_data")
  out, cfg, exp, state = _tiny_trained_run(tmp_path, capsys, trials=1)
  seen, saved = [], []
  episode = mod.plant_episode_fn(exp.task, cfg.planner, 1, 4, chunk=2)
  keys = jax.random.split(jax.random.key(0), 2)
  data = mod.collect(episode, keys, on_episode=saved.append,
                     progress_fn=lambda e, done: seen.append((e, done)))
  assert data["obs"].shape == (2, 4, exp.task.observation_size)
  assert seen == [(0, 2), (0, 4), (1, 2), (1, 4)] and [d["obs"].shape[0] for d in saved] == [1, 2]
  resumed = mod.collect(episode, keys, saved[0])     # interrupted after episode 0
  for k in mod.FIELDS:
    np.testing.assert_array_equal(resumed[k], data[k])
  batched = make_true_model_episodes(      # the episodes one at a time are the batch's
      exp.task, dataclasses.replace(cfg.planner, propagation="expectation", particles=1),
      max_delay=1, steps=4, per_step=True)(jax.random.split(jax.random.key(0), 2), 1)
  np.testing.assert_allclose(data["reward"], batched.reward, rtol=1e-5, atol=1e-5)
  flat = lambda x: np.asarray(x).reshape(-1, x.shape[-1])
  np.testing.assert_allclose(exp.task.true_dynamics(flat(data["obs"]), flat(data["action"])),
                             flat(data["next_obs"]), rtol=1e-5, atol=1e-5)
  rows = {k: data[k][0] for k in ("obs", "action", "next_obs")}
  n = int(state.buffer.size[0])
  buf = mod.with_rows(state.buffer, *rows.values(), repeat=3)
  assert buf.capacity == n + 12 and buf.size.tolist() == [n + 12]
  np.testing.assert_array_equal(buf.obs[0, :n], state.buffer.obs[0, :n])
  np.testing.assert_array_equal(buf.action[0, n:], np.tile(rows["action"], (3, 1)))
  keys = jax.random.split(jax.random.key(9), 1)
  empty = [np.zeros((0, v.shape[-1]), np.float32) for v in rows.values()]
  _, control = mod.refit(exp, state.model, mod.with_rows(state.buffer, *empty), 2, keys)
  ref, _ = jax.vmap(exp.model._train)(keys, state.model, state.buffer)   # TINY: 2 epochs
  for a, b in zip(jax.tree_util.tree_leaves(control), jax.tree_util.tree_leaves(ref)):
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)
  _, shorter = mod.refit(exp, state.model, mod.with_rows(state.buffer, *empty), 1, keys)
  assert not np.allclose(shorter.params["layer_0"]["kernel"], ref.params["layer_0"]["kernel"])
  model, plant = mod.refit(exp, state.model, buf, 2, keys)
  assert not np.allclose(plant.params["layer_0"]["kernel"], control.params["layer_0"]["kernel"])
  held = {k: data[k][1:] for k in ("obs", "action", "next_obs")}
  scale = np.ones((1, exp.task.observation_size), np.float32) * 2.0
  errs = mod.held_out_errors(model, plant, held, scale, [1], dim=0)
  pred = model.predict(None, jax.tree_util.tree_map(lambda x: x[0], plant), held["obs"][0],
                       held["action"][0], mode="expectation")
  direct = np.abs(np.asarray(pred) - held["next_obs"][0]) / 2.0
  assert errs[1]["all"] == pytest.approx(float(direct.mean()), rel=1e-5)
  assert errs[1]["dim"] == pytest.approx(float(direct[:, 0].mean()), rel=1e-5)
  npz, js = tmp_path / "plant.npz", tmp_path / "p.json"
  argv = [str(out), "--data", str(npz), "--episodes", "2", "--steps", "4", "--chunk", "2",
          "--epochs", "1", "--repeat", "1", "2", "--k", "1", "2", "--dim", "0", "--replan",
          "--out", str(js)]
  assert mod.main(argv) == 0
  first = json.loads(js.read_text())
  assert [r["models"] for r in first["rows"]] == ["checkpoint", "run", "plant x1", "plant x2"]
  assert len(first["rows"][1]["replan_returns"]) == 1 and len(first["plant_returns"]) == 2
  assert "wrote" in capsys.readouterr().out
  again = argv[:argv.index("--repeat")] + ["--repeat", "1", "--k", "1", "2", "--dim", "0",
                                            "--out", str(js)]
  assert mod.main(again) == 0
  assert "read 2 plant episodes" in capsys.readouterr().out
  second = json.loads(js.read_text())["rows"]
  assert [r["errors"] for r in second] == [r["errors"] for r in first["rows"][:3]]
  with pytest.raises(SystemExit, match="holds"):       # stored with 4 steps an episode
    mod.main([a if a != "4" else "2" for a in again])
  with pytest.raises(SystemExit, match="held out"):
    mod.main(again + ["--train-episodes", "2"])


def test_fixed_baselines_match_a_python_loop(tmp_path, capsys):
  """experiments/fixed_baselines.py: each episode's return is that of stepping the task by hand
  with the same reset and actions; zero actions cost nothing, random ones cost control; a run's
  episodes split into the returns it logged."""
  mod = _experiment_script("fixed_baselines")
  from dats_jax import envs
  env = envs.make("pendulum-mbbl")
  res = mod.baselines("pendulum-mbbl", 6, 3, seed=4, dims=(2,))
  for name, scale in (("zero", 0.0), ("random", 1.0)):
    for i, key in enumerate(jax.random.split(jax.random.key(4), 3)):
      k_reset, k_act = jax.random.split(key)
      acts = scale * jax.random.uniform(k_act, (6, env.action_size), minval=-1.0, maxval=1.0)
      state, total = env.reset(k_reset), 0.0
      for a in acts:
        state = env.step(state, a)
        total += float(state.reward)
      assert res[name]["returns"][i] == pytest.approx(total, rel=1e-5, abs=1e-4)
  cart = envs.make("cartpole")          # episodes that end: nothing counts after the end
  res_c = mod.baselines("cartpole", 80, 3, seed=4, dims=(0,))
  for i, key in enumerate(jax.random.split(jax.random.key(4), 3)):
    k_reset, k_act = jax.random.split(key)
    acts = jax.random.uniform(k_act, (80, cart.action_size), minval=-1.0, maxval=1.0)
    state, total, steps = cart.reset(k_reset), 0.0, 0
    for a in acts:
      state, steps = cart.step(state, a), steps + 1
      total += float(state.reward)
      if float(state.done):
        break
    assert steps < 80 and res_c["random"]["returns"][i] == pytest.approx(total, abs=1e-4)
  assert res_c["random"]["length_mean"] < 80
  with pytest.raises(ValueError, match="outside the 4 observation"):
    mod.baselines("cartpole", 5, 1, dims=(4,))
  assert res["zero"]["control_part_mean"] == 0.0
  assert res["random"]["control_part_mean"] < 0.0
  assert res["random"]["state_part_mean"] + res["random"]["control_part_mean"] == pytest.approx(
      res["random"]["mean"], rel=1e-5)
  out = tmp_path / "b.json"
  assert mod.main(["--env", "pendulum-mbbl", "--steps", "6", "--seeds", "3", "--seed", "4",
                   "--out", str(out)]) == 0
  assert json.loads(out.read_text())["zero"]["returns"] == pytest.approx(res["zero"]["returns"])
  with pytest.raises(SystemExit, match="must be positive"):
    mod.main(["--env", "pendulum-mbbl", "--steps", "0"])

  run = tmp_path / "run"
  assert _run(["train", "--env", "pendulum-mbbl", "--seeds", "2", "--trials", "2", "--out",
               str(run)] + TINY, capsys)[0] == 0
  logged = [json.loads(x)["eval/returns"] for x in (run / "metrics.jsonl").read_text().splitlines()]
  parts = mod.run_parts(run, (1, 2))
  assert parts["returns"] == pytest.approx([logged[1][0], logged[2][0], logged[1][1],
                                             logged[2][1]], abs=0.02)
  assert parts["state_part_mean"] + parts["control_part_mean"] == pytest.approx(parts["mean"])
  assert mod.run_parts(run)["trials"] == [0, 2]
  with pytest.raises(ValueError, match="outside"):
    mod.run_parts(run, (2, 3))
  with pytest.raises(SystemExit, match="20-step episodes"):
    mod.main(["--env", "pendulum-mbbl", "--steps", "6", "--seeds", "2", "--runs", str(run)])
  assert mod.main(["--env", "pendulum-mbbl", "--steps", "20", "--seeds", "2", "--runs",
                   str(run), "--out", str(out)]) == 0
  assert json.loads(out.read_text())["runs"][str(run)]["trials"] == [0, 2]


def test_host_cpu_names_the_model_and_its_vector_extensions(tmp_path):
  """provenance.host_cpu reads /proc/cpuinfo's first model name and the vector extensions XLA
  compiles for (x86 flags, ARM features), and falls back to platform where the file is missing."""
  from dats_jax import provenance
  x86 = tmp_path / "x86"
  x86.write_text("processor\t: 0\nmodel name\t: AMD EPYC 9654\nflags\t\t: fpu sse2 avx fma avx2 "
                 "avx512f avx512bw\n\nprocessor\t: 1\nmodel name\t: other\nflags\t\t: fpu\n")
  assert provenance.host_cpu(str(x86)) == "AMD EPYC 9654 [avx avx2 fma avx512f]"
  arm = tmp_path / "arm"
  arm.write_text("processor\t: 0\nFeatures\t: fp asimd sve\nCPU part\t: 0xd4f\n")
  assert provenance.host_cpu(str(arm)) == "0xd4f [asimd sve]"
  assert provenance.host_cpu(str(tmp_path / "missing"))
