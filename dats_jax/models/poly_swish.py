"""swish without the special-function unit: a polynomial on packed float16 pairs (experimental).

The fp8 whole-horizon kernel's "tanh" swish spends one MUFU.TANH an activation, 512 a thread a
step at walker2d sizes, and a warp's MUFU takes 8 cycles of its SM partition's special-function
unit (16 results a clock an SM), against one for a packed float16 FMA on two activations. Here
swish runs on the FMA pipes only, through the identity

    swish(2t) = 2t sigmoid(2t) = 2 relu(t) - r(|t|),   r(u) = 2u / (1 + e^(2u)),

with r a degree-``DEGREE`` polynomial in v = 2 min(u, BOUND) / BOUND - 1 (so v in [-1, 1], where
monomials stay well conditioned in float16), fitted toward the smallest largest error on
[0, BOUND] by reweighted least squares (:func:`coefficients`). Past BOUND r is held at
r(BOUND) ~ 5e-4. Every operation is one instruction on a float16 pair: abs, min, one FMA for v,
DEGREE FMAs (Horner), max and a last FMA, 11 instructions a pair at degree 6, beside the pair's
conversions (float32 to float16, float16 to fp8) that "tanh-f16" also has.

The float16 result is rounded to fp8 by the kernel (3 mantissa bits); on a float16 grid the
polynomial is within 4e-3 of swish for |t| < 1 and 0.5% relative where |swish| > 0.5
(``tests/test_fp8_rollout.py``), well under fp8's 6%. t = h / 2, the fp8 kernel's argument.

Measured, an experiment that failed (H200, 778466f; benchmarks/README.md): the fp8 kernel with
it took x1.052 of its "tanh" time and the planner x1.134, so a step is not bound by MUFU; and
its states were 4x as far from float32 after one step (5.6e-3 against 1.4e-3; the same ratio
interpreted at walker2d sizes), since its error is smooth in t and adds up over a layer's
inputs where fp8's roundings do not. The planner does not offer it.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

BOUND = 5.0   # u beyond which r is held constant
DEGREE = 6


@functools.lru_cache(maxsize=None)
def coefficients(bound: float = BOUND, degree: int = DEGREE) -> tuple[float, ...]:
  """-c_0 .. -c_degree, float16 values: r(u) ~ sum_i c_i v^i on u in [0, bound], v = 2u /
  bound - 1 (negated, so that the kernel's last FMA adds them to 2 relu(t)). Fitted on 4001
  points by least squares reweighted 300 times toward the points of largest error, held to
  r(bound) at v = 1 (and c_0 set so that the float16 coefficients sum to it there): past the
  bound swish(2t) is -r(bound) (5e-4 at 5), which fp8 rounds to 0 as it does the true value."""
  u = np.linspace(0.0, bound, 4001)
  target = 2.0 * u / (1.0 + np.exp(2.0 * u))
  basis = np.vander(2.0 * u / bound - 1.0, degree + 1, increasing=True)
  end = np.ones((1, degree + 1))                     # the basis at v = 1
  weight = np.ones_like(u)
  for _ in range(300):
    wb = basis * weight[:, None]
    system = np.block([[2.0 * wb.T @ wb, end.T], [end, np.zeros((1, 1))]])
    c = np.linalg.solve(system, np.concatenate([2.0 * wb.T @ (target * weight),
                                                target[-1:]]))[:-1]
    err = np.abs(basis @ c - target)
    weight = weight * (err / err.max()) ** 0.3 + 1e-3 * weight
  neg = [float(np.float16(-x)) for x in c]
  neg[0] = float(np.float16(-target[-1] - sum(neg[1:])))
  return tuple(neg)


def swish_emulated(t, bound: float = BOUND, degree: int = DEGREE):
  """What :func:`swish_packed` computes, in XLA ops (the interpreter's path): each float16
  FMA as an exact float32 product and sum rounded once to float16. t float32 [..] -> float16."""
  f16 = lambda x: x.astype(jnp.float16).astype(jnp.float32)  # noqa: E731
  c = coefficients(bound, degree)
  t = f16(t)
  v = f16(jnp.minimum(jnp.abs(t), f16(jnp.float32(bound))) * f16(jnp.float32(2.0 / bound)) - 1.0)
  q = f16(v * c[-1] + c[-2])
  for ci in reversed(c[:-2]):
    q = f16(q * v + ci)
  return (jnp.maximum(t, 0.0) * 2.0 + q).astype(jnp.float16)


def swish_packed(t, bound: float = BOUND, degree: int = DEGREE):
  """swish(2t) on packed float16 pairs (Mosaic GPU only): t a WGMMA-layout float32 value [64,
  N] -> float16 [64, N], no MUFU instruction."""
  from jax._src.lib.mlir import ir
  from jax.experimental.mosaic.gpu import fragmented_array as fa
  from jax.experimental.pallas import mosaic_gpu as plgpu
  fma = fa.FragmentedArray._lift_fast_packed_instr("fma.rn.f16x2", "fma.rn.f16")
  c = coefficients(bound, degree)
  layout = plgpu.Layout.WGMMA

  @plgpu.inline_mgpu(arg_types=(layout,), return_type=plgpu.ShapeDtypeStruct(
      t.shape, jnp.float16, layout=layout))
  def run(_, t):
    t = t.astype(ir.F16Type.get())
    v = t.abs().min(bound)._pointwise(fma, 2.0 / bound, -1.0)    # 2 min(|t|, B) / B - 1
    q = v._pointwise(fma, c[-1], c[-2])
    for ci in reversed(c[:-2]):
      q = q._pointwise(fma, v, ci)                               # q v + c_i
    return t.max(0.0)._pointwise(fma, 2.0, q)                    # 2 relu(t) - r(|t|)

  return run(t)
