"""Ways of making the fp8 kernel's action operand [K, H, R', 32] from CEM's samples, timed in
turn.

    python benchmarks/fp8_actions.py --out fp8_actions.jsonl     # walker2d target sizes
    python benchmarks/fp8_actions.py --small                     # CPU smoke run

On an H100 (d252e0b) the planner's largest XLA fusion beside the fp8 kernel was this operand's
pad and rounding: 15.7 us a CEM iteration, against 6.7 us for the bf16 kernel's operand of
the same bytes (16 bf16 columns), as if the fusion's cost went by elements, not bytes. Each
case makes the same bytes from samples [N, H, A] (broadcast over P particles, then grouped by
member as TSinf's whole-horizon roll-out groups them, normalised and rounded):

- ``pad``: the fp8 wrapper's way until now: the rounded actions set into zeros [K, H, R', 32];
- ``words``: four fp8 columns to a uint32 word: the normalised actions padded in float32,
  rounded, bitcast to [K, H, R', 8] uint32 and back;
- ``bf16``: the bf16 kernel's operand (16 bf16 columns), for comparison only.

Each program makes the operand ``--calls`` times in a device loop (the samples shifted each
time), so a launch's cost is paid as in the planner's loop, and keeps every operand made
(optimization_barrier) so that none is skipped. On an H200 (c5b989d) the three took 25.6, 25.6 and 23.8 us an operand: the loop's own cost
(a while loop's step, the shifted samples, the barrier) hides the operand's, so this shape of
loop decides nothing yet. One JSON line per case: compile s, median and
least ms per operand (benchmarking.time_interleaved), and whether its bytes are ``pad``'s.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
import numpy as np

from dats_jax import benchmarking
from dats_jax.models import fp8_rollout
from dats_jax.planning.propagation import _to_members

CASES = ("pad", "words", "bf16")


def _members(samples, k: int, p: int):
  """[N, H, A] -> [K, H, N P / K, A]: as propagation's whole-horizon roll-out lays them out."""
  n, h, a = samples.shape
  acts = jnp.broadcast_to(jnp.swapaxes(samples, 0, 1)[:, :, None, :], (h, n, p, a))
  return _to_members(acts, k)


def operand_fn(name: str, k: int, p: int, rows: int):
  """fn(samples [N, H, A], mean [K, A], inv [K, A]) -> the kernel's action operand."""
  def fn(samples, mean, inv):
    acts = _members(samples, k, p)
    if name != "bf16":
      return fp8_rollout.action_operand(acts, mean, inv, rows, name)
    normed = (acts - mean[:, None, None]) * inv[:, None, None]
    kk, h, r, a = acts.shape
    return jnp.zeros((kk, h, rows, 16), jnp.bfloat16).at[:, :, :r, :a].set(
        normed.astype(jnp.bfloat16))
  return fn


def looped(fn, calls: int):
  """``calls`` operands in a device loop, each from samples shifted by its index."""
  def run(samples, mean, inv):
    def body(i, acc):
      out = jax.lax.optimization_barrier(fn(samples + 1e-3 * i.astype(samples.dtype), mean,
                                            inv))
      return acc + out.reshape(-1)[:1].astype(jnp.float32)
    return jax.lax.fori_loop(0, calls, body, jnp.zeros((1,), jnp.float32))
  return run


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true", help="CPU sizes")
  ap.add_argument("--cases", nargs="*", default=list(CASES), choices=CASES)
  ap.add_argument("--calls", type=int, default=50, help="operands a program makes")
  ap.add_argument("--rounds", type=int, default=10)
  ap.add_argument("--repeats", type=int, default=10)
  ap.add_argument("--out", help="JSON lines, one per case")
  args = ap.parse_args(argv)
  n, h, a, k, p, block = (500, 30, 6, 5, 20, 128) if not args.small else (16, 4, 2, 2, 2, 64)
  r = n * p // k
  rows = -(-r // block) * block
  keys = jax.random.split(jax.random.key(0), 3)
  samples = jax.random.uniform(keys[0], (n, h, a), minval=-1, maxval=1)
  mean = 0.1 * jax.random.normal(keys[1], (k, a))
  inv = jnp.exp(0.2 * jax.random.normal(keys[2], (k, a)))
  ref = np.asarray(jax.jit(operand_fn("pad", k, p, rows))(samples, mean, inv)).view(np.uint8)
  same = {}
  for name in args.cases:
    got = np.asarray(jax.jit(operand_fn(name, k, p, rows))(samples, mean, inv))
    same[name] = bool(name != "bf16" and np.array_equal(got.view(np.uint8), ref))
  rows_out = benchmarking.time_interleaved(
      [(looped(operand_fn(c, k, p, rows), args.calls), (samples, mean, inv))
       for c in args.cases], rounds=args.rounds, repeats=args.repeats)
  env = benchmarking.environment()
  lines = []
  for name, row in zip(args.cases, rows_out):
    line = {"case": name, "calls": args.calls, "shape": [k, h, rows, a],
            "compile_s": row["compile_s"],
            "us_per_operand_median": 1e3 * row["run_ms_median"] / args.calls,
            "us_per_operand_min": 1e3 * row["run_ms_min"] / args.calls,
            "same_bytes_as_pad": same[name], "environment": env}
    lines.append(line)
    print(f"actions {name}: {line['us_per_operand_median']:.2f} us an operand (least "
          f"{line['us_per_operand_min']:.2f}), same bytes as pad: {same[name]}, compile "
          f"{row['compile_s']:.1f} s")
  if args.out:
    with open(args.out, "w") as f:
      for line in lines:
        f.write(json.dumps(line) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
