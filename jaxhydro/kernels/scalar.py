"""Arithmetic on scalars that folds constants: the language of the fast kernels.

A *scalar* here is either a Python float (a constant known when the kernel is
traced: a joint axis entry, a structural zero) or a JAX array of shape ()
(a traced value: an angle, a mass). Under `jax.vmap` a traced scalar becomes a
(B,) array, so code written on scalars has the batch as the only axis of every
intermediate: no small minor axis, which is what XLA on a CPU wants.

The helpers fold what is known: ``mul(0.0, x)`` is the constant 0.0 and emits
no operation, ``mul(1.0, x)`` is x, ``add(0.0, x)`` is x. Vectors are tuples
of 3 scalars; a rotation is a 3x3 tuple of scalars. Constant folding of the
geometry (axes, fixed rotations, zero offsets) is what makes a generic
Newton-Euler recursion as cheap as a hand-expanded closed form.
"""

from __future__ import annotations

import math
import numbers

import jax
import jax.numpy as jnp
from jax.custom_batching import custom_vmap

from .. import _xla

_SNAP = 1e-15  # constants this close to 0 or +-1 are taken as exactly 0 or +-1


def is_const(a) -> bool:
    return isinstance(a, numbers.Real)


def const(c: float) -> float:
    """A Python float, with round-off around 0 and +-1 snapped (cos(pi/2) -> 0)."""
    c = float(c)
    for v in (0.0, 1.0, -1.0):
        if abs(c - v) < _SNAP:
            return v
    return c


def add(a, b):
    if is_const(a) and is_const(b):
        return a + b
    if is_const(a) and a == 0:
        return b
    if is_const(b) and b == 0:
        return a
    return a + b


def neg(a):
    return -a


def sub(a, b):
    if is_const(b) and b == 0:
        return a
    if is_const(a) and a == 0:
        return neg(b)
    if not is_const(a) and a is b:
        return 0.0
    return a - b


def mul(a, b):
    if is_const(a) and is_const(b):
        return a * b
    if is_const(a):
        a, b = b, a
    if is_const(b):  # a traced
        if b == 0:
            return 0.0
        if b == 1:
            return a
        if b == -1:
            return -a
    return a * b


def total(*terms):
    """Sum of scalars, constants folded."""
    out = 0.0
    for t in terms:
        out = add(out, t)
    return out


def dot(a, b):
    return total(*(mul(x, y) for x, y in zip(a, b)))


def vadd(a, b):
    return tuple(add(x, y) for x, y in zip(a, b))


def vsub(a, b):
    return tuple(sub(x, y) for x, y in zip(a, b))


def vscale(s, a):
    return tuple(mul(s, x) for x in a)


def cross(a, b):
    return (
        sub(mul(a[1], b[2]), mul(a[2], b[1])),
        sub(mul(a[2], b[0]), mul(a[0], b[2])),
        sub(mul(a[0], b[1]), mul(a[1], b[0])),
    )


def matvec(m, v):
    return tuple(dot(row, v) for row in m)


def matTvec(m, v):
    """m^T v."""
    return tuple(total(*(mul(m[k][i], v[k]) for k in range(len(v)))) for i in range(len(m[0])))


def zeros(n=3):
    return (0.0,) * n


def spd_solve(a, b):
    """x with a x = b for a symmetric positive definite n x n `a` (tuples of
    scalars), by an unrolled LDL^T factorisation: no square roots, one
    reciprocal per pivot."""
    n = len(b)
    low = [[None] * n for _ in range(n)]
    dinv = [None] * n
    d = [None] * n
    for j in range(n):
        dj = a[j][j]
        for k in range(j):
            dj = sub(dj, mul(mul(low[j][k], low[j][k]), d[k]))
        d[j] = dj
        dinv[j] = 1.0 / dj
        for i in range(j + 1, n):
            s = a[i][j]
            for k in range(j):
                s = sub(s, mul(mul(low[i][k], low[j][k]), d[k]))
            low[i][j] = mul(s, dinv[j])
    y = [None] * n
    for i in range(n):
        s = b[i]
        for k in range(i):
            s = sub(s, mul(low[i][k], y[k]))
        y[i] = s
    x = [None] * n
    for i in reversed(range(n)):
        s = mul(y[i], dinv[i])
        for k in range(i + 1, n):
            s = sub(s, mul(low[k][i], x[k]))
        x[i] = s
    return tuple(x)



def _sum_form(values):
    stacked = jnp.stack(values)
    out = jnp.sum(jnp.stack([stacked, jnp.zeros_like(stacked)]), axis=0)
    return tuple(out[i] for i in range(len(values)))


def _product_form(values):
    stacked = jnp.stack(values)
    out = jnp.eye(len(values), dtype=stacked.dtype) @ stacked
    return tuple(out[i] for i in range(len(values)))


def _barrier_form(values):
    return (_sum_form if _xla.small_loops() else _product_form)(values)


_barrier = custom_vmap(_barrier_form)


@_barrier.def_vmap
def _barrier_vmap(axis_size, in_batched, values):
    """Under vmap: the batched values, (B,) arrays, stacked here as (k, B), the batch
    last; the others (the same for every sample) are left as they are."""
    flags = tuple(in_batched[0])
    batched = iter(_barrier_form(tuple(v for v, b in zip(values, flags) if b)) if any(flags) else ())
    return tuple(next(batched) if b else v for v, b in zip(values, flags)), flags


@jax.custom_jvp
def _identity(values):
    return _barrier(values)


@_identity.defjvp
def _identity_jvp(primals, tangents):
    return _identity(primals[0]), tangents[0]


def materialize(values):
    """The traced scalars `values` (a tuple) computed here, once.

    XLA on a CPU fuses cheap elementwise producers into every consumer, and
    counts sin and cos as cheap: a cos shared by twenty expressions is computed
    twenty times. Passing the values through an operation XLA does not fuse into
    its consumers makes them computed once and read from memory (under vmap: one
    (k, B) array in cache, the batch last: a `custom_vmap` rule stacks them so;
    vmap's own batching of the stack would put the batch first, which is slower).
    An optimization barrier would say the same,
    but XLA's CPU pipeline removes barriers before fusion. The operation: a sum
    with zeros where XLA runs small loops as one kernel (`jaxhydro._xla.small_loops`,
    jaxhydro's default: a library call, such as Eigen's dot, would keep a loop from
    being one kernel), else a product with the identity matrix (without those flags
    XLA hands the sum to YNNPACK, which is slower at large batches). Its derivative is
    the identity (`custom_jvp`: forward and reverse mode).
    """
    return _identity(tuple(values))


def materialize_in_gradient(values):
    """`materialize` where the values are differentiated (by `jax.grad`, `jax.jvp`...),
    the values as they are elsewhere; Python numbers (folded constants) pass through.

    A value computed once in the forward pass serves its consumers; in reverse mode it
    also feeds the backward pass's partials, and XLA's fusion copies its chain into
    each of those kernels too (several times the forward's multiplies). There a value read from
    memory costs less than its chain recomputed, and the same holds for the cotangents
    arriving at it (`_linear_copy`). In the forward pass the barrier costs more than it
    saves at large batches, so it is left out there."""
    values = tuple(values)
    traced = [i for i, v in enumerate(values) if not isinstance(v, numbers.Number)]
    out = list(values)
    for i, v in zip(traced, _identity_in_gradient(tuple(values[i] for i in traced))):
        out[i] = v
    return tuple(out)


@jax.custom_jvp
def _identity_in_gradient(values):
    return values


@_identity_in_gradient.defjvp
def _identity_in_gradient_jvp(primals, tangents):
    return _identity(primals[0]), tuple(_linear_copy(t) for t in tangents[0])


def _linear_copy(t):
    """t as t 1 + t 0, a sum over a broadcast: a reduction, which XLA does not fuse into
    its consumers, and so is its transpose, so in reverse mode the cotangent arriving
    here is computed once too."""
    weights = jnp.asarray([1.0, 0.0], jnp.result_type(t))
    return jnp.sum(jnp.broadcast_to(t, (2, *jnp.shape(t))) * weights.reshape((2,) + (1,) * jnp.ndim(t)), axis=0)


# sin and cos together: fdlibm's kernels on [-pi/4, pi/4] after a three-part Cody-Waite
# reduction by pi/2 (the reduction's tail dropped: about 1 ulp for |x| < 1e5 rad)
_PIO2 = (1.57079632673412561417e00, 6.07710050650619224932e-11, 2.02226624879595063154e-21)
_SIN = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
        2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)  # fmt: skip
_COS = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
        -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)  # fmt: skip


def _horner(coefficients, z):
    out = coefficients[-1]
    for c in coefficients[-2::-1]:
        out = out * z + c
    return out


@jax.custom_jvp
def sincos(x):
    """(sin x, cos x) of a traced scalar, sharing one range reduction: elementwise
    multiply-adds that XLA vectorises, faster than jnp.sin and jnp.cos together
    on a CPU, within 1 ulp of them for joint angles (|x| < 1e5
    rad); NaN and inf give NaN. Its derivative is (cos x, -sin x) of the same values."""
    n = jnp.round(x * (2 / math.pi))
    r = ((x - n * _PIO2[0]) - n * _PIO2[1]) - n * _PIO2[2]  # x - n pi/2, |r| <= pi/4
    z = r * r
    sin_r = r + r * z * _horner(_SIN, z)
    cos_r = 1.0 - 0.5 * z + z * z * _horner(_COS, z)
    quadrant = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4: x = n pi/2 + r
    odd = (quadrant == 1.0) | (quadrant == 3.0)
    sin_x, cos_x = jnp.where(odd, cos_r, sin_r), jnp.where(odd, sin_r, cos_r)
    return (jnp.where(quadrant >= 2.0, -sin_x, sin_x),
            jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos_x, cos_x))  # fmt: skip


@sincos.defjvp
def _sincos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    sin_x, cos_x = sincos(x)
    return (sin_x, cos_x), (cos_x * t, -sin_x * t)
