"""The benchmark scripts' own logic: benchmarks/ptxas_report.py's reading of a ptxas report and
a SASS listing (hand-written here in the tools' formats), and the kernel options that
benchmarks/profile_planner.py's cases pass to the benchmark problem; that every shell script
parses, and experiments/gpu_pending.sh's bookkeeping of what fits its time."""

import importlib.util
import json
import os
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).parent.parent


def _module(name="ptxas_report"):
  path = ROOT / "benchmarks" / f"{name}.py"
  spec = importlib.util.spec_from_file_location(name, path)
  mod = importlib.util.module_from_spec(spec)
  spec.loader.exec_module(mod)
  return mod


PTXAS = """\
ptxas info    : 0 bytes gmem
ptxas info    : Compiling entry function 'kernel_a' for 'sm_90a'
ptxas info    : Function properties for kernel_a
    0 bytes stack frame, 0 bytes spill stores, 0 bytes spill loads
ptxas info    : Used 168 registers, used 1 barriers, 384 bytes cmem[0]
ptxas info    : Compiling entry function 'kernel_b' for 'sm_90a'
ptxas info    : Function properties for kernel_b
    96 bytes stack frame, 120 bytes spill stores, 88 bytes spill loads
ptxas info    : Used 255 registers, 1024 bytes smem, 384 bytes cmem[0]
ptxas info    : (C7515) Potential Performance Loss: wgmma.mma_async instructions are serialized \
due to the presence of Extern calls in the function 'kernel_b'.
"""

SASS = """\
	code for sm_90a
		Function : kernel_b
        /*0000*/                   MOV R1, c[0x0][0x28] ;
        /*0010*/                   USETMAXREG.DEALLOC.CTAPOOL 0x18 ;
        /*0020*/                   STL.64 [R1+0x8], R4 ;
        /*0030*/                   HGMMA.64x128x16.F32.BF16 R24, gdesc[UR4], R24 ;
        /*0038*/                   WARPGROUP.DEPBAR.LE gsb0, 0x0 ;
        /*0040*/                   LDL.64 R4, [R1+0x8] ;
        /*0050*/                   LDL R6, [R1+0x10] ;
        /*0060*/              @!P0 MUFU.TANH R6, R6 ;
		Function : kernel_a
        /*0000*/                   MOV R1, c[0x0][0x28] ;
        /*0010*/                   EXIT ;
"""

# nvdisasm's listing of a cubin (what Mosaic GPU's MOSAIC_GPU_DUMP_SASS writes): data sections
# whose byte lines carry addresses too, and the code under .text.<function>:
NVDISASM = """\
//--------------------- .debug_frame              --------------------------
        /*0000*/ 	.byte	0xff, 0xff, 0xff, 0xff
//--------------------- .text.kernel_c --------------------------
	.section	.text.kernel_c,"ax",@progbits
.text.kernel_c:
.L_x_1:
        /*0000*/                   MUFU.TANH R227, R88 ;
        /*12270*/                   QGMMA.64x128x32.F32.E4M3.E4M3 R24, gdesc[UR4], R24 ;
        /*12280*/              @!P1 BRA `(.L_x_1) ;
//--------------------- .nv.shared.reserved.0      --------------------------
        /*0000*/ 	.zero	16
"""


def test_ptxas_and_sass_counts(tmp_path):
  mod = _module()
  rows = mod.parse_ptxas(PTXAS)
  assert [r["function"] for r in rows] == ["kernel_a", "kernel_b"]
  assert rows[0] == {"function": "kernel_a", "arch": "sm_90a", "stack_frame_bytes": 0,
                     "spill_store_bytes": 0, "spill_load_bytes": 0, "registers": 168}
  assert rows[1]["registers"] == 255 and rows[1]["smem_bytes"] == 1024
  assert (rows[1]["spill_store_bytes"], rows[1]["spill_load_bytes"]) == (120, 88)
  sass = mod.parse_sass(SASS)
  assert sass[0] == {"function": "kernel_b", "local_loads": 2, "local_stores": 1, "wgmma": 1,
                     "wgmma_waits": 1, "setmaxnreg": 1, "instructions": 8,
                     "opcodes": {"LDL": 2, "HGMMA": 1, "MOV": 1, "MUFU": 1, "STL": 1,
                                 "USETMAXREG": 1, "WARPGROUP": 1}}
  assert mod.parse_warnings(PTXAS) == [
      "wgmma.mma_async instructions are serialized due to the presence of Extern calls in the "
      "function 'kernel_b'."]
  assert sass[1]["local_loads"] == sass[1]["local_stores"] == 0 and sass[1]["instructions"] == 2
  (nv,) = mod.parse_sass(NVDISASM)       # the code section only; fp8 MMAs are QGMMA
  assert (nv["function"], nv["instructions"], nv["wgmma"]) == ("kernel_c", 3, 1)
  assert nv["opcodes"] == {"BRA": 1, "MUFU": 1, "QGMMA": 1}
  # A dump directory and a log file together; each row names its file.
  (tmp_path / "dump").mkdir()
  (tmp_path / "dump" / "k.ptxas").write_text(PTXAS)
  (tmp_path / "dump" / "k.sass").write_text(SASS)
  (tmp_path / "log.txt").write_text("noise\n" + PTXAS)
  out = tmp_path / "r.json"
  mod.main([str(tmp_path / "dump"), str(tmp_path / "log.txt"), "--out", str(out)])
  rep = json.loads(out.read_text())
  assert [r["file"] for r in rep["ptxas"]] == ["k.ptxas"] * 2 + ["log.txt"] * 2
  assert [r["file"] for r in rep["sass"]] == ["k.sass"] * 2
  assert [w["file"] for w in rep["warnings"]] == ["k.ptxas", "log.txt"]


def test_planner_case_takes_and_records_the_wgmma_kernel_options():
  """profile_planner's cases are PlannerConfig fields: the wgmma kernels' swish and mma
  options reach the benchmark problem and its record, and a bad one is refused there."""
  from dats_jax import benchmarking
  small = dict(problem="pendulum", population=8, elites=2, iterations=1, hidden=(16,),
               horizon=3, propagation="expectation", particles=1, compute_dtype="bfloat16",
               delay=1, max_delay=2)
  _, _, info = benchmarking.planner_case(kernel="wgmma", swish="tanh", mma="overlap", **small)
  assert (info["kernel"], info["swish"], info["mma"]) == ("wgmma", "tanh", "overlap")
  assert "swish" not in benchmarking.planner_case(kernel="xla", **small)[2]
  with pytest.raises(ValueError, match="serial or overlap"):
    benchmarking.planner_case(kernel="wgmma", mma="eager", **small)


def test_planner_case_plans_several_actions_a_call_as_a_python_loop_of_single_plans():
  """``plans_per_call`` M: one call plans M actions in a device loop, the warm start carried;
  the same as M single-plan calls in a Python loop, each given the state the last returned
  and the loop's keys (the first a single plan's key); its record counts M plans' model
  evaluations, planner_throughput's ms per action is a call's over M and the seeds; M below 1
  is refused."""
  import jax
  import numpy as np
  from dats_jax import benchmarking
  small = dict(problem="pendulum", population=8, elites=2, iterations=2, hidden=(8,),
               horizon=3, propagation="tsinf", particles=5, delay=1, max_delay=2, seeds=2)
  fn3, args, info3 = benchmarking.planner_case(plans_per_call=3, **small)
  fn1, args1, info1 = benchmarking.planner_case(**small)
  assert info3["model_evaluations"] == 3 * info1["model_evaluations"]
  assert (info3["plans_per_call"], info1["plans_per_call"]) == (3, 1)
  got = np.asarray(jax.jit(fn3)(*args))                            # [M, seeds, A]
  assert got.shape == (3, 2, 1)
  # the reference: the planner's act called once a plan, the state handed on in Python
  from dats_jax.models import DynamicsModel, EnsembleConfig
  from dats_jax.planning import PlannerConfig, make_model_planner
  model = DynamicsModel(EnsembleConfig(5, (8,), weight_decays=(0.0, 0.0)), 3, 1)
  cfg = PlannerConfig(horizon=3, population=8, elites=2, iterations=2, particles=5,
                      propagation="tsinf")
  planner = make_model_planner(cfg, model, benchmarking._bench_reward,
                               benchmarking._bench_termination, 1)
  act = jax.jit(jax.vmap(planner.act, in_axes=(0, 0, 0, 0, 0, None)))
  k, states, ps, obs, pending, delay = args
  keys = [k, *jax.random.split(jax.random.fold_in(k, 1), 2)]
  want = []
  for key in keys:
    action, ps, _ = act(jax.random.split(key, 2), states, ps, obs, pending, delay)
    want.append(np.asarray(action))
  np.testing.assert_allclose(got, np.stack(want), rtol=1e-5, atol=1e-6)
  np.testing.assert_allclose(got[0], np.asarray(jax.jit(fn1)(*args1)), rtol=1e-5, atol=1e-6)
  assert not np.allclose(got[0], got[1])
  timed = benchmarking.planner_throughput(repeats=1, plans_per_call=3, **small)
  assert timed["ms_per_action"] == pytest.approx(timed["ms_per_call"] / (3 * 2))  # M x seeds
  with pytest.raises(ValueError, match="plans_per_call"):
    benchmarking.planner_case(plans_per_call=0, **small)


def test_kernel_gaps_charges_each_idle_stretch_to_the_kernel_after_it():
  """Hand-made timelines (ns): a stretch runs from the latest end so far, so a kernel inside
  another's span leaves no gap; the totals are per call and the longest stretch is kept."""
  from dats_jax import benchmarking
  ev = [("b", 1_000_000, 1_500_000), ("a", 0, 800_000), ("c", 1_100_000, 1_200_000),
        ("a", 2_000_000, 2_100_000), ("b", 2_400_000, 2_500_000)]
  got = benchmarking.kernel_gaps(ev, calls=2)
  # gaps: 0.2 ms before b (after a's end at 0.8), none before c (inside b), 0.5 ms before
  # the second a (after b's end at 1.5), 0.3 ms before the second b
  assert abs(got["gap_ms_per_call"] - 0.5) < 1e-12
  by = {g["name"]: g for g in got["gaps_before"]}
  assert set(by) == {"a", "b"}
  assert abs(by["b"]["ms_per_call"] - 0.25) < 1e-12 and by["b"]["count_per_call"] == 1
  assert abs(by["b"]["max_us"] - 300.0) < 1e-9
  assert abs(by["a"]["ms_per_call"] - 0.25) < 1e-12 and by["a"]["count_per_call"] == 0.5
  assert [g["name"] for g in got["gaps_before"]][:2] in (["a", "b"], ["b", "a"])


def test_time_jitted_warms_up_for_the_given_time_before_timing():
  """The compiled function runs until ``warmup_s`` seconds have passed (and no run longer),
  then ``repeats`` timed runs follow: counted and clocked by a host callback that takes at
  least 40 ms a call."""
  import time

  import jax
  import jax.numpy as jnp

  from dats_jax import benchmarking
  calls = []

  def slow(x):
    start = time.perf_counter()
    time.sleep(0.04)
    calls.append((start, time.perf_counter()))
    return x

  fn = lambda x: jax.pure_callback(slow, jax.ShapeDtypeStruct((), jnp.float32), x)  # noqa: E731
  res = benchmarking.time_jitted(fn, jnp.float32(1.0), repeats=2, warmup_s=0.2)
  warm = res["warmup_runs"]
  assert warm >= 2 and len(calls) == warm + 2          # 40 ms runs cannot fill 0.2 s in one
  assert calls[warm - 2][1] - calls[0][0] < 0.2        # it stopped once 0.2 s had passed
  assert res["run_ms_min"] >= 40.0
  calls.clear()
  assert benchmarking.time_jitted(fn, jnp.float32(1.0), repeats=1, warmup_s=0)["warmup_runs"] == 1
  assert len(calls) == 2


def _events(tid, regions):
  """Chrome-trace B/E events of (name, begin, end) regions in clock cycles, as Mosaic GPU's
  profiler writes them (ts in thousands of cycles)."""
  out = []
  for name, b, e in regions:
    out += [{"name": name, "ph": "B", "ts": b / 1e3, "pid": 1, "tid": tid},
            {"name": name, "ph": "E", "ts": e / 1e3, "pid": 1, "tid": tid}]
  return out


def test_kernel_trace_is_summed_per_role_region_step_and_chunk():
  """benchmarks/wgmma_rollout_profile.py's reading of a kernel trace: one instance with one
  compute warp group (tid 1) and the copy warp group (tid 2), two steps of two chunks."""
  mod = _module("wgmma_rollout_profile")
  compute = [("actions_wait", 0, 10), ("chunk_wait", 10, 110), ("mma_wait", 150, 170),
             ("chunk_wait", 170, 190), ("mma_drain", 200, 260), ("swish", 260, 300),
             ("actions_wait", 400, 405), ("chunk_wait", 405, 505), ("mma_wait", 505, 525),
             ("chunk_wait", 525, 545), ("mma_drain", 545, 605), ("swish", 605, 800)]
  copy = [("slot_wait", 5, 105), ("slot_wait", 300, 700)]
  trace = {"traceEvents": _events(1, compute) + _events(2, copy)}
  by_tid = mod.regions(trace)
  assert by_tid[1][:2] == [("actions_wait", 0.0, 10.0), ("chunk_wait", 10.0, 110.0)]
  got = mod.summarise(by_tid, groups=1, chunks=2)
  comp = got["compute"]
  assert comp["warp_groups"] == 1 and comp["mean_span_cycles"] == 800
  assert comp["regions"]["chunk_wait"]["count_per_warp_group"] == 4
  assert comp["regions"]["chunk_wait"]["cycles_per_warp_group"] == 240
  assert comp["regions"]["swish"]["share"] == pytest.approx(235 / 800)
  inside = 10 + 100 + 20 + 20 + 60 + 40 + 5 + 100 + 20 + 20 + 60 + 195
  assert comp["outside_regions_share"] == pytest.approx(1 - inside / 800)
  assert comp["step_cycles"] == {"median": 400, "min": 400, "max": 400, "n": 1}
  # Chunk 0 waited 100 cycles for its weights each step, and its MMAs 20 cycles (mma_wait
  # after chunk 1 is issued); chunk 1 waited 20 and drained 60.
  assert comp["per_chunk"] == [{"chunk": 0, "chunk_wait": 100, "mma_wait": 20},
                               {"chunk": 1, "chunk_wait": 20, "mma_drain": 60}]
  assert comp["timeline_step_1"][:3] == [("actions_wait", 0, 5), ("chunk_wait", 5, 100),
                                         ("mma_wait", 105, 20)]
  assert got["copy"]["regions"]["slot_wait"]["cycles_per_warp_group"] == 500
  assert got["copy"]["mean_span_cycles"] == 695


def test_kernel_trace_timeline_windows_one_instance_and_draws_it(tmp_path):
  """benchmarks/plot_kernel_trace.py: the window of one step of the second instance (one
  compute warp group, tids 3 and 4) holds its regions from that step's actions_wait, clipped
  to the next step's, and a gzipped trace becomes a PNG."""
  import gzip
  mod = _module("plot_kernel_trace")
  compute = [("actions_wait", 0, 10), ("chunk_wait", 10, 110), ("swish", 260, 300),
             ("actions_wait", 400, 405), ("chunk_wait", 405, 505), ("swish", 605, 800),
             ("actions_wait", 900, 905)]
  copy = [("slot_wait", 5, 105), ("slot_wait", 300, 700), ("slot_wait", 850, 950)]
  other = [("actions_wait", 0, 1), ("swish", 1, 2)]
  trace = {"traceEvents": _events(1, other) + _events(2, other) + _events(3, compute)
           + _events(4, copy)}
  rows, lo, span = mod.window(mod.regions(trace), groups=1, instance=1, first_step=1, steps=1)
  assert (lo, span) == (0.0, 500.0)
  assert rows[0] == ("compute 0", [("actions_wait", 0, 5), ("chunk_wait", 5, 105),
                                   ("swish", 205, 400)])
  assert rows[1] == ("copy", [("slot_wait", -100, 300), ("slot_wait", 450, 550)])
  with pytest.raises(SystemExit, match="3 steps"):
    mod.window(mod.regions(trace), groups=1, instance=1, first_step=3, steps=1)
  path = tmp_path / "trace.json.gz"
  with gzip.open(path, "wt") as f:
    json.dump(trace, f)
  out = tmp_path / "timeline.png"
  assert mod.main([str(path), "--groups", "1", "--instance", "1", "--out", str(out)]) == 0
  assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_kernel_trace_longer_than_the_spare_shared_memory_is_refused():
  """rollout_sampled with trace_dir checks, before lowering, that a compute warp group's
  regions fit the shared memory the kernel leaves spare (2 steps at walker2d sizes, 128 rows,
  3 slots; more at 64 rows)."""
  import jax
  import jax.numpy as jnp
  from dats_jax.models import DynamicsModel, EnsembleConfig, wgmma_rollout as wr
  model = DynamicsModel(EnsembleConfig(5, (200, 200, 200, 200)), 17, 6)
  state = model.init(jax.random.key(0))
  packed = wr.pack_rollout(model.elite_params(state), state.normalizer, 17,
                           model.absolute_targets)
  assert wr.trace_events(256, 2, 3) == 95 and wr.trace_events(256, 1, 3) > 1900
  with pytest.raises(ValueError, match="trace at most 2 steps"):
    wr.rollout_sampled(packed, jnp.zeros((5, 128, 17)), jnp.zeros((5, 3, 128, 6)),
                       jnp.zeros((5, 3, 128, 17)), block_rows=128, slots=3, interpret=False,
                       trace_dir="unused", half_chunks=False)


def test_model_training_times_vmapped_seeds_as_the_trainer_trains_them():
  """``seeds`` > 1 trains that many ensembles in one vmapped call (each its own parameters and
  buffer copy); the steps counted are one seed's, so the rates are per seed."""
  from dats_jax import benchmarking
  kw = dict(batch_size=16, data_size=64, epochs=2, obs_size=3, action_size=1, hidden=(8,),
            ensemble_size=5, repeats=1)
  one, two = benchmarking.model_training(**kw), benchmarking.model_training(seeds=2, **kw)
  assert (one["seeds"], two["seeds"]) == (1, 2)
  assert one["grad_steps"] == two["grad_steps"] == 2 * 4
  assert two["samples_per_s"] == pytest.approx(two["grad_steps_per_s"] * 16)


SCRIPTS = sorted(str(p.relative_to(ROOT)) for d in ("benchmarks", "experiments", ".ci")
                 for p in (ROOT / d).iterdir() if p.suffix == ".sh" or p.name == "run")


@pytest.mark.parametrize("script", SCRIPTS)
def test_shell_scripts_parse(script):
  """Every shell script parses (``bash -n``): a GPU call lost to a typo costs a session's
  device time."""
  proc = subprocess.run(["bash", "-n", str(ROOT / script)], capture_output=True, text=True)
  assert proc.returncode == 0, proc.stderr


def test_gpu_pending_skips_what_does_not_fit_and_refuses_unknown_pieces(tmp_path):
  """experiments/gpu_pending.sh with no time left runs nothing and says so piece by piece, in
  the order asked; an unknown piece stops it with status 2 and the list of known ones."""
  env = {**os.environ, "OUT": str(tmp_path), "GPU_PENDING_LIMIT": "0",
         "GPU_PENDING": "pendprof variants e2efast"}
  script = str(ROOT / "experiments" / "gpu_pending.sh")
  proc = subprocess.run(["bash", script], env=env, cwd=ROOT, capture_output=True, timeout=60)
  assert proc.returncode == 0
  *lines, done = (tmp_path / "pending.txt").read_text().splitlines()
  assert [x.split(":")[0] for x in lines] == ["pendprof", "variants", "e2efast"]
  assert all("skipped" in x and "s left" in x for x in lines) and done.startswith("done"), lines
  assert sorted(os.listdir(tmp_path)) == ["pending.txt"]
  env["GPU_PENDING"] = "pendprof nosuchpiece"
  proc = subprocess.run(["bash", script], env=env, cwd=ROOT, capture_output=True, text=True,
                        timeout=60)
  assert proc.returncode == 2 and "unknown piece nosuchpiece" in proc.stderr
  env.pop("GPU_PENDING")                                   # the default pieces, in their order
  (tmp_path / "pending.txt").unlink()
  subprocess.run(["bash", script], env=env, cwd=ROOT, capture_output=True, timeout=60, check=True)
  *lines, _ = (tmp_path / "pending.txt").read_text().splitlines()
  assert [x.split(":")[0] for x in lines] == ["target"]


def test_gpu_pending_packs_its_outputs_into_the_eight_files_a_call_returns(tmp_path):
  """Past 8 files under $OUT (what a device call brings back), gpu_pending.sh packs all but
  the archives into results.tgz and traces/ into traces.tgz, losing none."""
  for i in range(9):
    (tmp_path / f"row{i}.json").write_text(str(i))
  (tmp_path / "traces" / "case").mkdir(parents=True)
  (tmp_path / "traces" / "case" / "t.json.gz").write_text("t")
  (tmp_path / "run.tgz").write_text("archive")
  env = {**os.environ, "OUT": str(tmp_path), "GPU_PENDING_LIMIT": "0", "GPU_PENDING": "unroll"}
  subprocess.run(["bash", str(ROOT / "experiments" / "gpu_pending.sh")], env=env, cwd=ROOT,
                 capture_output=True, timeout=60, check=True)
  assert sorted(os.listdir(tmp_path)) == ["results.tgz", "run.tgz", "traces.tgz"]
  import tarfile
  with tarfile.open(tmp_path / "results.tgz") as t:
    names = sorted(t.getnames())
    assert names == ["pending.txt"] + [f"row{i}.json" for i in range(9)]
    assert t.extractfile("row4.json").read() == b"4"
  with tarfile.open(tmp_path / "traces.tgz") as t:
    assert "traces/case/t.json.gz" in t.getnames()


def test_pick_case_takes_the_least_compile_plus_run_time(tmp_path, capsys):
  """benchmarks/pick_case.py (which sets the e2e's unroll in gpu_pending.sh): the row of least
  compile_s + calls x ms_per_call wins, so a faster program that compiles too long for the
  run loses; rows with errors or missing timings are passed over; none timed: exit 1."""
  mod = _module("pick_case")
  path = tmp_path / "rows.jsonl"
  path.write_text("".join(json.dumps(r) + "\n" for r in (
      {"unroll": 1, "compile_s": 7.0, "ms_per_call": 10.7},
      {"unroll": 2, "compile_s": 9.0, "ms_per_call": 10.0},
      {"unroll": 5, "error": "too many registers"},
      {"unroll": 8, "ms_per_call": 1.0},
      {"unroll": 10, "compile_s": 60.0, "ms_per_call": 9.0})))
  assert mod.main([str(path), "--key", "unroll", "--calls", "10000"]) == 0
  out, err = capsys.readouterr()
  assert out == "2\n" and "unroll 10: compile 60.0 s + 10000 x 9.000 ms = 150.0 s" in err
  assert mod.main([str(path), "--key", "unroll", "--calls", "100000"]) == 0
  assert capsys.readouterr().out == "10\n"          # a long enough run pays the compile
  assert mod.main([str(path), "--key", "unroll", "--calls", "0"]) == 0
  assert capsys.readouterr().out == "1\n"
  (tmp_path / "bad.jsonl").write_text(json.dumps({"unroll": 3, "error": "x"}) + "\n")
  assert mod.main([str(tmp_path / "bad.jsonl"), "--key", "unroll", "--calls", "1"]) == 1
  assert capsys.readouterr().out == ""
  assert mod.main([str(tmp_path / "absent.jsonl"), "--key", "unroll", "--calls", "1"]) == 1
  with pytest.raises(SystemExit):
    mod.main([str(path), "--key", "unroll", "--calls", "-1"])


def test_faster_flags_compares_the_first_timed_rows_and_says_so(tmp_path, capsys):
  """benchmarks/faster_flags.py (which decides whether gpu_pending.sh's e2e pieces take the
  graph flags): exit 0 only when the other file's first error-free row is at least the gain
  faster; rows with errors are passed over; a missing timing is 'not faster'."""
  mod = _module("faster_flags")

  def rows(name, *values):
    path = tmp_path / name
    path.write_text("".join(json.dumps(v) + "\n" for v in values))
    return str(path)

  base = rows("base.jsonl", {"error": "boom"}, {"ms_per_action": 10.0}, {"ms_per_action": 1.0})
  assert mod.first_timing(base) == 10.0
  fast = rows("fast.jsonl", {"ms_per_action": 9.4})
  slow = rows("slow.jsonl", {"ms_per_action": 9.6})
  assert mod.main([base, fast]) == 0 and "faster by 5%" in capsys.readouterr().out
  assert mod.main([base, slow]) == 1 and "not by 5%" in capsys.readouterr().out
  assert mod.main([base, slow, "--gain", "0.03"]) == 0
  broken = rows("broken.jsonl", {"error": "lowering failed"})
  assert mod.main([base, broken]) == 1 and "no timing" in capsys.readouterr().out
  assert mod.main([base, str(tmp_path / "absent.jsonl")]) == 1
  with pytest.raises(SystemExit):
    mod.main([base, fast, "--gain", "1.5"])


def test_time_interleaved_rotates_the_programs_each_round():
  """benchmarking.time_interleaved runs every program ``repeats`` times a round, in an order
  rotated by one each round, and reports each program's rounds apart."""
  import jax
  import jax.numpy as jnp
  from dats_jax import benchmarking
  calls = []

  def program(i):
    def fn(x):
      jax.debug.callback(lambda: calls.append(i), ordered=True)
      return x * (i + 1)
    return fn, (jnp.ones(3),)

  rows = benchmarking.time_interleaved([program(0), program(1), program(2)], rounds=3,
                                       repeats=2, warmup_s=0.0)
  jax.effects_barrier()
  assert calls == [0, 0, 1, 1, 2, 2] + [1, 1, 2, 2, 0, 0] + [2, 2, 0, 0, 1, 1]
  assert [len(r["round_ms_medians"]) for r in rows] == [3, 3, 3]
  assert all(r["run_ms_min"] <= r["run_ms_median"] for r in rows)
  assert [float(r["output"][0]) for r in rows] == [1.0, 2.0, 3.0]


def test_ab_planner_compares_cases_in_one_process_and_checks_their_actions(tmp_path):
  """benchmarks/ab_planner.py: one row per case with its ratio to the first; --same-actions
  passes plans that agree (the horizon loop unrolled or not) and fails one that differs
  (fewer CEM iterations), with exit status 1; a case planning several actions a call is
  compared by its first plan."""
  mod = _module("ab_planner")
  out = tmp_path / "ab.jsonl"
  rc = mod.main(["--small", "--rounds", "2", "--repeats", "1", "--case", '{"unroll": 1}',
                 "--case", '{"unroll": 2}', "--case", '{"iterations": 1}',
                 "--case", '{"unroll": 1, "plans_per_call": 2}',
                 "--same-actions", "1e-6", "--out", str(out)])
  rows = [json.loads(line) for line in out.read_text().splitlines()]
  assert rc == 1
  assert [r["case"] for r in rows] == [{"unroll": 1}, {"unroll": 2}, {"iterations": 1},
                                       {"unroll": 1, "plans_per_call": 2}]
  assert rows[3]["max_action_diff_from_first"] <= 1e-6
  assert rows[0]["ratio_to_first"] == 1.0 and len(rows[0]["round_ms_medians"]) == 2
  assert rows[1]["max_action_diff_from_first"] <= 1e-6 < rows[2]["max_action_diff_from_first"]
  assert rows[0]["min_delay"] == 2 and rows[2]["iterations"] == 1


def test_wgmma_rollout_check_plans_each_chunk_layout_against_float32(monkeypatch):
  """wgmma_rollout_check.py --plans: precision_check runs the whole-horizon kernel with each
  chunk layout named (the kernel's default passes no chunk options), at walker2d sizes; an
  unknown layout is refused, and off a GPU the plans are skipped with the reason recorded."""
  mod = _module("wgmma_rollout_check")
  seen = []

  def fake_check(**kw):
    seen.append(kw)
    return {"max_action_diff": 0.01, "max_action_diff_float32_vs_float32": 0.3,
            "mean_return_rel_gap": 0.001, "mean_return_rel_gap_float32_vs_float32": 0.02}

  monkeypatch.setattr(mod.benchmarking, "precision_check", fake_check)
  monkeypatch.setattr(mod.jax, "default_backend", lambda: "gpu")
  rows = [mod._plans(w, False) for w in ("default", "whole", "pipelined", "whole,fp8")]
  assert [r["chunks"] for r in rows] == ["default", "whole", "pipelined", "whole,fp8"]
  assert [kw["compute_dtype"] for kw in seen] == ["bfloat16"] * 3 + ["float8_e4m3fn"]
  assert all(kw["kernel"] == "wgmma-rollout" and kw["propagation"] == "tsinf"
             and kw["particles"] == 20 and kw["block_rows"] == 128 for kw in seen)
  assert "half_chunks" not in seen[0] and "stagger" not in seen[0]
  assert (seen[1]["half_chunks"], seen[1]["stagger"]) == (False, False)
  assert (seen[2]["half_chunks"], seen[2]["stagger"]) == (True, "across")
  with pytest.raises(SystemExit):
    mod._plans("quarters", False)
  monkeypatch.setattr(mod.jax, "default_backend", lambda: "cpu")
  assert "skipped" in mod._plans("default", False) and len(seen) == 4


def test_noise_draws_times_each_way_and_the_unrolled_cem_plans_the_same(tmp_path):
  """benchmarks/noise_draws.py: one row per way of drawing the kernel's noise, each a standard
  normal sample (moments of its draws); an unknown way is refused. And the CEM iterations
  unrolled (PlannerConfig.cem_unroll) plan the same actions as the loop."""
  mod = _module("noise_draws")
  out = tmp_path / "noise.jsonl"
  assert mod.main(["--small", "--rounds", "1", "--repeats", "1", "--out", str(out)]) == 0
  rows = [json.loads(line) for line in out.read_text().splitlines()]
  assert [r["draw"] for r in rows] == list(mod.DRAWS)
  for r in rows:
    assert abs(r["mean"]) < 0.1 and abs(r["std"] - 1.0) < 0.1 and r["run_ms_median"] > 0
  with pytest.raises(SystemExit, match="--draws takes"):
    mod.main(["--small", "--draws", "philox"])
  ab = _module("ab_planner")
  rc = ab.main(["--small", "--rounds", "1", "--repeats", "1", "--case", "{}",
                "--case", '{"cem_unroll": 2}', "--same-actions", "1e-6"])
  assert rc == 0


def test_fp8_actions_times_each_packing_and_checks_their_bytes(tmp_path):
  """benchmarks/fp8_actions.py --small: one row per way of making the fp8 kernel's action
  operand, in the order asked, each timed per operand; both fp8 packings write pad's bytes,
  bf16 (another operand) is marked as not."""
  mod = _module("fp8_actions")
  out = tmp_path / "actions.jsonl"
  assert mod.main(["--small", "--rounds", "1", "--repeats", "1", "--calls", "2",
                   "--out", str(out)]) == 0
  rows = [json.loads(line) for line in out.read_text().splitlines()]
  assert [r["case"] for r in rows] == list(mod.CASES)
  assert [r["same_bytes_as_pad"] for r in rows] == [True, True, False]
  assert all(r["us_per_operand_median"] > 0 and r["calls"] == 2 for r in rows)


def test_fp8_rollout_check_compares_both_kernels_states(tmp_path):
  """benchmarks/fp8_rollout_check.py --small --staggered --variants (interpreted, untimed): a
  row for the bf16 kernel and one for the fp8 kernel unstaggered (its default), staggered and
  with the bias added before halving and a clip, each with its states' distance from float32
  at every step; the fp8 kernel's states are the fp8 emulation's (to 1e-4) and further from
  float32 than bf16's."""
  mod = _module("fp8_rollout_check")
  out = tmp_path / "fp8.json"
  assert mod.main(["--small", "--staggered", "--variants", "bias+clip", "paired+live",
                   "--out", str(out)]) == 0
  rec = json.loads(out.read_text())
  bf16, fp8, staggered, halved, paired = rec["cases"]
  assert (bf16["kernel"], fp8["kernel"], staggered["kernel"]) == ("bf16", "fp8",
                                                                  "fp8,staggered")
  assert halved["options"] == {"halved_bias": False, "clip": True}
  assert max(halved["max_abs_err_by_step_vs_fp8_emulation"]) < 1e-4
  assert paired["options"] == {"paired_draws": True, "live_hidden": 40}
  assert max(paired["max_abs_err_by_step_vs_fp8_emulation"]) < 1e-4   # on its own draws
  assert fp8["slots"] == staggered["slots"] == 2
  assert (fp8["stagger"], staggered["stagger"]) == (0, 1)
  assert len(fp8["max_abs_err_by_step_vs_float32"]) == rec["size"]["horizon"] == 3
  for row in (fp8, staggered):
    assert max(row["max_abs_err_by_step_vs_fp8_emulation"]) < 1e-4
  assert fp8["max_abs_err_by_step_vs_float32"][-1] > bf16["max_abs_err_by_step_vs_float32"][-1]
  assert rec["environment"]["jax"]
