"""Model FLOPs of a JAX function, counted from its jaxpr: 2 per multiply-add of every matrix product and
convolution, forward and backward alike, as MFU is conventionally defined (elementwise work and
reductions are left out).

Why not XLA's cost analysis: on the GPU it leaves library calls out. A cuDNN convolution counts 0 in the
compiled module, and a lowered module counts nothing at all (session 46: a 2.4 GFLOP bf16 convolution
came out as 6.6 MFLOP compiled and 0 lowered on an H200). The jaxpr is the same on every backend, so
one model gets one count on CPU and GPU, whichever kernels run it.
"""
from __future__ import annotations

import math

import jax
import jax.extend.core as jex


def _sub_jaxprs(value):
  """The jaxprs an equation's parameter holds (pjit, custom_vjp, remat, cond's branches, ...)."""
  if isinstance(value, jex.ClosedJaxpr):
    return [value.jaxpr]
  if isinstance(value, jex.Jaxpr):
    return [value]
  if isinstance(value, (tuple, list)):
    return [j for v in value for j in _sub_jaxprs(v)]
  return []


def dot_general_flops(eqn) -> float:
  (lhs_contract, _), _ = eqn.params['dimension_numbers']
  lhs = eqn.invars[0].aval.shape
  out = eqn.outvars[0].aval.shape
  return 2.0 * math.prod(out) * math.prod(lhs[d] for d in lhs_contract)


def conv_flops(eqn) -> float:
  """2 x output elements x (kernel window x input features of the kernel). A dilated input (the
  backward pass of a strided convolution) puts holes between the input's pixels that no kernel spends
  work on, so the taps are divided by the dilation."""
  dn = eqn.params['dimension_numbers']
  rhs = eqn.invars[1].aval.shape
  out = eqn.outvars[0].aval.shape
  window = math.prod(rhs[d] for d in dn.rhs_spec[2:])
  in_features = rhs[dn.rhs_spec[1]]
  holes = math.prod(eqn.params.get('lhs_dilation') or (1,))
  return 2.0 * math.prod(out) * window * in_features / holes


COUNTED = {'dot_general': dot_general_flops, 'conv_general_dilated': conv_flops}


def jaxpr_flops(jaxpr) -> float:
  total = 0.0
  for eqn in jaxpr.eqns:
    name = eqn.primitive.name
    if name in COUNTED:
      total += COUNTED[name](eqn)
      continue
    if name == 'cond':  # one branch runs: count the dearest
      total += max(jaxpr_flops(b.jaxpr) for b in eqn.params['branches'])
      continue
    inner = sum(jaxpr_flops(j) for v in eqn.params.values() for j in _sub_jaxprs(v))
    if name == 'scan':
      inner *= eqn.params['length']
    total += inner  # a while loop's body counts once: its trip count is not known before it runs
  return total


def model_flops(fn, *args, **kwargs) -> float:
  """Matrix-product and convolution FLOPs of one call fn(*args, **kwargs), from its jaxpr (traced only:
  nothing is compiled or run). Arguments may be arrays or jax.ShapeDtypeStruct."""
  return jaxpr_flops(jax.make_jaxpr(fn)(*args, **kwargs).jaxpr)
