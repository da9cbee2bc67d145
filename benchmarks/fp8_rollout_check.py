"""The whole-horizon kernel on fp8 operands beside the bf16 one: time and states (issue #7).

    python benchmarks/fp8_rollout_check.py --out fp8.json            # GPU, walker2d sizes
    python benchmarks/fp8_rollout_check.py --small                   # CPU interpreter

Both kernels (``fp8_rollout.rollout_sampled`` and ``wgmma_rollout.rollout_sampled`` with its
default chunk layout) roll the same rows of a walker2d-sized ensemble (5 members x 2,000 rows,
30 steps, the noise drawn in the kernel from the same seed words) from weights packed once
(the fp8 kernel's with ``pack``'s 64 state columns; the planner's default is 32 where S <= 32,
the ``states32`` variant);
they are timed in turn over ``--rounds`` rounds (``benchmarking.time_interleaved``), and each
one's states are compared with the flax ensemble's in float32 ("highest") on the same draws,
and the fp8 kernel's also with the XLA layers' fp8 emulation (what it should compute). Fresh
weights with a spread normaliser, as ``wgmma_rollout_check.py``; ``--bf16-turns`` also times
the bf16 kernel with its compute warp groups taking turns; ``--slots`` times the fp8
kernel with other ring slot counts too, ``--staggered`` also with each layer's column blocks
staggered (``stagger=True``; the default since 2026-12-25 is unstaggered, the compute warp
groups taking turns to issue their MMAs), and ``--variants`` with
the activation arithmetic's options away from the kernel's defaults: each variant names some
of bias (the bias added before halving: ``halved_bias=False``), clip (clip before the
conversion to fp8: ``clip=True``), tanh-f16, exact, poly-f16, half-poly, linear or zero
(the swish; linear and zero are ablations, no activation and every activation 0, to time
what the swish costs),
staggered, unstaggered,
pingpong (the two compute warp groups take turns to issue their MMAs: ``pingpong=True``;
nopingpong: not), copydraws (the copy warp group draws the noise: ``copy_draws=True``),
states32 (packed with 32 state columns: ``pack(..., state_columns=32)``), narrow (hidden
layers packed at a multiple of 32, 224: ``hidden_multiple=NARROW``, the 32-byte swizzle),
swizzle32 (the 32-byte swizzle at 256), carry (the states carried in registers from step
to step: ``carry_state=True``, the default since 2026-12-25; nocarry: not), early (the noise
drawn while the last hidden layer multiplies: ``early_draws=True``, the default unstaggered;
late: after the heads), paired (two draws a hash, Box-Muller's cosine and sine:
``paired_draws=True``; compared with references on those draws), slotsN (N ring slots),
live (each layer's swish for the 200 units only, zeros stored in the padding:
``live_hidden=200``; the same numbers), narrowsample (each step's sample for S rounded up
to 8 columns, 24 of 32: ``narrow_sample=True``; the same states), joined by "+"
(e.g. ``bias+clip``, the kernel before 2026-12-25). A variant that fails to compile becomes a
row with its error; the others are timed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import jax
import jax.numpy as jnp

from dats_jax import benchmarking
from dats_jax.models import DynamicsModel, EnsembleConfig, fp8_rollout, hashed_noise
from dats_jax.models import wgmma_rollout
from dats_jax.models.dynamics import Normalizer


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU sizes, interpreted, 64 rows")
  ap.add_argument("--rounds", type=int, default=10)
  ap.add_argument("--repeats", type=int, default=20)
  ap.add_argument("--block-rows", type=int, default=128)
  ap.add_argument("--slots", type=int, nargs="*", default=[],
                  help="fp8 ring slot counts to time beside the default")
  ap.add_argument("--staggered", action="store_true",
                  help="also time the fp8 kernel staggered (stagger=True, its default slots)")
  ap.add_argument("--variants", nargs="*", default=[],
                  help="fp8 kernel options to time beside the default, each of bias, clip, "
                       "tanh-f16, exact, poly-f16, half-poly, linear, zero (ablations: no "
                       "activation, every activation 0), staggered, unstaggered, "
                       "pingpong, nopingpong, "
                       "copydraws, states32, narrow, swizzle32, slotsN joined by '+'")
  ap.add_argument("--bf16-turns", action="store_true",
                  help="also time the bf16 kernel with its compute warp groups taking turns "
                       "(pingpong=True), by default and with whole chunks, and whole alone")
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  if args.small:
    k, s, a, hidden, h, r, block = 2, 3, 2, (40, 40), 3, 64, 64
  else:
    k, s, a, hidden, h, r, block = 5, 17, 6, (200, 200, 200, 200), 30, 2000, args.block_rows
  model = DynamicsModel(EnsembleConfig(k, hidden, weight_decays=(0.0,) * (len(hidden) + 1)), s, a)
  keys = jax.random.split(jax.random.key(1), 6)
  params = model.elite_params(model.init(jax.random.key(0)))
  norm = Normalizer(jax.random.normal(keys[0], (s + a,)),
                    jnp.exp(0.3 * jax.random.normal(keys[1], (s + a,))))
  x0 = jax.random.normal(keys[2], (k, r, s))
  acts = jax.random.uniform(keys[3], (k, h, r, a), minval=-1, maxval=1)
  seeds = hashed_noise.noise_seeds(keys[4], k)
  eps = hashed_noise.kernel_noise(seeds, h, r, s)

  def reference(dtype, eps=eps):
    @jax.jit
    def run(x0):
      def step(x, inp):
        act, e = inp
        mean, logvar = model.apply(params, norm, model.inputs(x, act), dtype)
        nxt = model.from_targets(x, mean + jnp.exp(0.5 * logvar) * e)
        return nxt, nxt
      _, traj = jax.lax.scan(step, x0, (jnp.swapaxes(acts, 0, 1), jnp.swapaxes(eps, 0, 1)))
      return jnp.swapaxes(traj, 0, 1)
    with jax.default_matmul_precision("highest"):
      return run(x0)

  full, emulated = reference("float32"), reference("float8_e4m3fn")
  refs = {False: (full, emulated)}
  if any("paired" in v.split("+") for v in args.variants):   # the same columns at 32 or 64
    paired = hashed_noise.kernel_noise(seeds, h, r, s, fp8_rollout.drawn_columns(s, 32))
    refs[True] = reference("float32", paired), reference("float8_e4m3fn", paired)
  p8 = fp8_rollout.pack(params, norm, s, model.absolute_targets)
  p16 = wgmma_rollout.pack_rollout(params, norm, s, model.absolute_targets)
  interpret = args.small or None
  cases = [("bf16", lambda p, x: wgmma_rollout.rollout_sampled(
      p, x, acts, seeds, block_rows=block, interpret=interpret), p16, {})]
  if args.bf16_turns:
    for name, kw in (("bf16,pingpong", {"pingpong": True}),
                     ("bf16,whole", {"half_chunks": False}),
                     ("bf16,whole,pingpong", {"half_chunks": False, "pingpong": True})):
      cases.append((name, lambda p, x, kw=kw: wgmma_rollout.rollout_sampled(
          p, x, acts, seeds, block_rows=block, interpret=interpret, **kw), p16,
          {"options": kw}))
  variants = [(slots, False) for slots in [None, *args.slots]]
  for slots, stagger in variants + [(None, True)] * args.staggered:
    name = "fp8" + ("" if slots is None else f",slots={slots}") + (",staggered" if stagger
                                                                    else "")
    cases.append((name, lambda p, x, slots=slots, stagger=stagger: fp8_rollout.rollout_sampled(
                      p, x, acts, seeds, block_rows=block, slots=slots, stagger=stagger,
                      interpret=interpret),
                  p8, {"stagger": stagger,
                       "slots": slots or fp8_rollout._slots(p8.ring.shape[2], block // 64,
                                                            p8.ring.shape[1],
                                                            stagger=stagger)}))
  tokens = {"bias": ("halved_bias", False), "clip": ("clip", True),
            "tanh-f16": ("swish", "tanh-f16"), "exact": ("swish", "exact"),
            "poly-f16": ("swish", "poly-f16"), "half-poly": ("swish", "half-poly"),
            "linear": ("swish", "linear"), "zero": ("swish", "zero"),
            "unstaggered": ("stagger", False), "staggered": ("stagger", True),
            "pingpong": ("pingpong", True), "nopingpong": ("pingpong", False),
            "copydraws": ("copy_draws", True), "swizzle32": ("swizzle", 32),
            "carry": ("carry_state", True), "early": ("early_draws", True),
            "nocarry": ("carry_state", False), "late": ("early_draws", False),
            "paired": ("paired_draws", True), "live": ("live_hidden", max(hidden)),
            "narrowsample": ("narrow_sample", True)}
  failed = []
  for variant in args.variants:
    names = variant.split("+")
    slot_names = [n for n in names if n.startswith("slots") and n[5:].isdigit()]
    packed = p8
    packing = {}
    if "states32" in names:             # packed with 32 state columns (pack's state_columns)
      names.remove("states32")
      packing["state_columns"] = 32
    if "narrow" in names:               # hidden layers padded to a multiple of 32 (224)
      names.remove("narrow")
      packing["hidden_multiple"] = fp8_rollout.NARROW
    if packing:
      packed = fp8_rollout.pack(params, norm, s, model.absolute_targets, **packing)
    if not all(n in tokens for n in names if n not in slot_names):
      raise SystemExit(f"--variants takes {', '.join(tokens)} or slotsN joined by '+', got "
                       f"{variant!r}")
    kw = dict(tokens[n] for n in names if n not in slot_names)
    kw.update(("slots", int(n[5:])) for n in slot_names)
    fn = (lambda p, x, kw=kw: fp8_rollout.rollout_sampled(p, x, acts, seeds, block_rows=block,
                                                            interpret=interpret, **kw))
    sc = packed.first.shape[-1]
    info = {"stagger": kw.get("stagger", False), "options": kw, "state_columns": sc,
            "padded_hidden": packed.ring.shape[2],
            "swizzle": fp8_rollout.layout_bytes(packed.ring.shape[2], kw.get("swizzle")),
            "slots": kw.get("slots") or fp8_rollout._slots(
                packed.ring.shape[2], block // 64, packed.ring.shape[1],
                stagger=kw.get("stagger", False), state_columns=sc)}
    try:
      if not args.small:                 # compiled here, so that a failure becomes a row
        t0 = time.perf_counter()
        jax.jit(fn).lower(packed, x0).compile()
        info["compile_s"] = time.perf_counter() - t0   # the timing's own is a cache hit
      cases.append(("fp8," + variant, fn, packed, info))
    except Exception as e:  # noqa: BLE001 - a variant that does not build is a result
      failed.append({"kernel": "fp8," + variant, **info,
                     "error": f"{type(e).__name__}: {e}"[:1500]})
      print(f"fp8,{variant}: failed: {failed[-1]['error'][:300]}", file=sys.stderr, flush=True)
  rows = []
  if args.small:                          # the interpreter stalls inside a jit: op by op
    for name, fn, packed, info in cases:
      with jax.disable_jit():
        got = fn(packed, x0)
      rows.append({"kernel": name, **info, "output": got})
  else:
    timed = benchmarking.time_interleaved([(fn, (packed, x0)) for _, fn, packed, _ in cases],
                                          rounds=args.rounds, repeats=args.repeats)
    rows = [{"kernel": name, **t, **info} for (name, _, _, info), t in zip(cases, timed)]
  env = benchmarking.environment()
  first = rows[0].get("run_ms_median")
  for row in rows:
    got = row.pop("output")
    full, emulated = refs[bool(row.get("options", {}).get("paired_draws"))]
    row["max_abs_err_by_step_vs_float32"] = [float(e) for e in
                                             jnp.abs(got - full).max(axis=(0, 2, 3))]
    if row["kernel"].startswith("fp8"):
      row["max_abs_err_by_step_vs_fp8_emulation"] = [float(e) for e in
                                                    jnp.abs(got - emulated).max(axis=(0, 2, 3))]
    if first:
      row["ratio_to_bf16"] = row["run_ms_median"] / first
      row["rounds_faster_than_bf16"] = sum(
          x < y for x, y in zip(row["round_ms_medians"], rows[0]["round_ms_medians"]))
    err = row["max_abs_err_by_step_vs_float32"]
    print(f"{row['kernel']:14s} " + (f"{row['run_ms_median']:.3f} ms (min {row['run_ms_min']:.3f}"
                                      f", x{row['ratio_to_bf16']:.3f} of bf16, faster in "
                                      f"{row['rounds_faster_than_bf16']}/{args.rounds} rounds, "
                                      f"compile {row['compile_s']:.1f} s) "
                                      if first else "")
          + f"states vs float32 {err[0]:.2e} after 1 step, {err[-1]:.2e} after {h}"
          + (f"; vs the fp8 emulation {row['max_abs_err_by_step_vs_fp8_emulation'][-1]:.2e}"
             if "max_abs_err_by_step_vs_fp8_emulation" in row else ""), file=sys.stderr,
          flush=True)
  emu = [float(e) for e in jnp.abs(refs[False][1] - refs[False][0]).max(axis=(0, 2, 3))]
  record = {"benchmark": "fp8_rollout_check", "environment": env,
            "size": {"members": k, "states": s, "actions": a, "hidden": hidden, "horizon": h,
                     "rows_per_member": r, "block_rows": block},
            "fp8_emulation_max_abs_err_by_step_vs_float32": emu, "cases": rows + failed}
  if args.out:
    with open(args.out, "w") as f:
      json.dump(record, f, indent=1)
  return 0


if __name__ == "__main__":
  sys.exit(main())
