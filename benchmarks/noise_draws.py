"""Ways of drawing one CEM iteration's TSinf noise for the whole-horizon kernel, timed in turn.

    python benchmarks/noise_draws.py --out noise.jsonl            # walker2d target sizes
    python benchmarks/noise_draws.py --small                      # CPU smoke run

On an H200 (commit 8eadcc6) the planner's largest kernel after the whole-horizon one was the
fusion that draws the noise [K, H, R, S] and pads it into the kernel's bf16 operand
[K, H, R', 64]: 0.13 ms a CEM iteration against 0.46 ms for the kernel. Each case here makes
that operand from one key (``--draws`` picks some):

- ``threefry``: ``jax.random.normal`` in float32, then the kernel wrapper's pad (the planner's
  way);
- ``threefry-only``: the same draw without the pad (what the pad costs);
- ``bits16``: one 32-bit threefry word per two draws, each half a 16-bit uniform
  ((u + 0.5) / 2^16) through the normal's inverse CDF (its tails end at 4.4 sigma: a
  uniform's smallest step is 2^-16);
- ``rbg``: ``jax.random.normal`` from an "rbg" key (XLA's RngBitGenerator; not safe to vmap
  as the planner's seeds are: jax draws a batch from the first key).

One JSON line per case: compile s, median and least ms a draw (benchmarking.time_interleaved),
and the mean and standard deviation of its draws.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax
import jax.numpy as jnp
from jax.scipy.special import ndtri

from dats_jax import benchmarking

DRAWS = ("threefry", "threefry-only", "bits16", "rbg")


def _pad(noise, rows: int):
  k, h, r, s = noise.shape
  return jnp.zeros((k, h, rows, 64), jnp.bfloat16).at[:, :, :r, :s].set(
      noise.astype(jnp.bfloat16))


def _bits16(key, shape):
  """Standard normal draws of ``shape`` from 16-bit uniforms, two to a threefry word."""
  *lead, s = shape
  words = jax.random.bits(key, (*lead, (s + 1) // 2), jnp.uint32)
  halves = jnp.stack([words & 0xFFFF, words >> 16], axis=-1).reshape(*lead, -1)[..., :s]
  return ndtri((halves.astype(jnp.float32) + 0.5) * (1.0 / 65536.0))


def draw_fn(name: str, shape, rows: int):
  """(fn(key) -> the kernel's noise operand or the bare draws, key)."""
  if name == "threefry":
    return lambda k: _pad(jax.random.normal(k, shape), rows), jax.random.key(0)
  if name == "threefry-only":
    return lambda k: jax.random.normal(k, shape), jax.random.key(0)
  if name == "bits16":
    return lambda k: _pad(_bits16(k, shape), rows), jax.random.key(0)
  if name == "rbg":
    return lambda k: _pad(jax.random.normal(k, shape), rows), jax.random.key(0, impl="rbg")
  raise SystemExit(f"--draws takes {', '.join(DRAWS)}, got {name!r}")


def main(argv=None) -> int:
  ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
  ap.add_argument("--small", action="store_true")
  ap.add_argument("--draws", nargs="*", default=list(DRAWS))
  ap.add_argument("--rounds", type=int, default=5)
  ap.add_argument("--repeats", type=int, default=20)
  ap.add_argument("--out")
  args = ap.parse_args(argv)
  k, h, r, s = (2, 4, 70, 3) if args.small else (5, 30, 2000, 17)
  rows = -(-r // 128) * 128
  built = [draw_fn(name, (k, h, r, s), rows) for name in args.draws]
  timed = benchmarking.time_interleaved([(fn, (key,)) for fn, key in built],
                                        rounds=args.rounds, repeats=args.repeats)
  env = benchmarking.environment()
  for name, t in zip(args.draws, timed):
    x = jnp.asarray(t["output"], jnp.float32)
    x = x[:, :, :r, :s] if x.shape[-1] != s else x
    row = {"part": "noise_draws", "draw": name, "shape": [k, h, r, s],
           **{n: v for n, v in t.items() if n != "output"},
           "mean": float(x.mean()), "std": float(x.std()), "environment": env}
    print(f"noise {name}: {t['run_ms_median']:.4f} ms (min {t['run_ms_min']:.4f}), compile "
          f"{t['compile_s']:.1f} s, mean {row['mean']:+.4f} std {row['std']:.4f}",
          file=sys.stderr, flush=True)
    if args.out:
      with open(args.out, "a") as f:
        f.write(json.dumps(row) + "\n")
  return 0


if __name__ == "__main__":
  sys.exit(main())
