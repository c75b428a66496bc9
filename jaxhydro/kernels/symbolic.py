"""Closed forms of an arm's dynamics (T, h and M of (1) and (15)), generated with sympy.

The folded Newton-Euler recursion of `kernels.arm` serves any arm at once. For
a geometry used often, a closed form is cheaper: `generate(spec)` runs the same
recursion symbolically (the geometry as numbers; masses, lengths, centres of
mass, inertias, payload and gravity as symbols, so they stay traced leaves),
expands T = M q'' + C(q, q') + g into its kinematic monomials, simplifies
each coefficient with trigonometric identities (M_12 = M_13 = 0 on the default
arm comes out exactly), builds h = dT/dq q' + dT/dq' q'' by differentiation,
gathers the parameters into base parameters (`_base_parameters`), nests the
result in q' and q'' (Horner's scheme), eliminates common subexpressions and
writes the result as a plain jnp module:
`parameters(p)` (the base parameters, once per rollout), `terms(b, q, qd, qdd)`
(T, h, M from them, once per RK4 stage) and `torque_terms(p, q, qd, qdd)` (both).

`load(spec)` finds a closed form by the geometry's key: shipped with the
package (`closed_forms/`, the default arm's) or generated before into the user
cache (`$JAXHYDRO_CACHE`, default ~/.cache/jaxhydro). Each module names the
digest of the generator's sources it came from (`generator_digest`); a cached one
from another generator is passed over (the recursion serves until it is generated
again), and the tests require the shipped one to be current. sympy is needed only
to generate. The tests hold every closed form to the recursion at 1e-12.
"""

from __future__ import annotations

import hashlib
import importlib.util
import os
import pathlib
import re

from . import arm as karm
from . import scalar as s

SHIPPED = pathlib.Path(__file__).parent / "closed_forms"
GENERATOR_SOURCES = ("symbolic.py", "arm.py", "scalar.py")  # what a closed form's text follows from
_LOADED: dict = {}


def generator_digest() -> str:
    """A digest of the generator's sources (this module, the recursion, the scalar ops)."""
    h = hashlib.sha256()
    for name in GENERATOR_SOURCES:
        h.update((pathlib.Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:16]


def digest_of(path: pathlib.Path) -> str | None:
    """The generator digest a closed-form module names in its first line, or None."""
    with open(path) as f:
        found = re.search(r"generator ([0-9a-f]{16})\)", f.readline())
    return found.group(1) if found else None


def spec_key(spec: karm.ArmSpec) -> str:
    """A stable name for the geometry (and structural zeros) of an arm."""
    return hashlib.sha256(repr(spec).encode()).hexdigest()[:16]


def cache_dir() -> pathlib.Path:
    root = os.environ.get("JAXHYDRO_CACHE") or pathlib.Path.home() / ".cache" / "jaxhydro"
    return pathlib.Path(root) / "closed_forms"


def _import(path: pathlib.Path):
    spec = importlib.util.spec_from_file_location(f"jaxhydro_closed_form_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load(spec: karm.ArmSpec):
    """The closed-form module for this geometry (`parameters`, `terms`, `torque_terms`), or None."""
    key = spec_key(spec)
    if key not in _LOADED:
        _LOADED[key] = None
        for folder in (SHIPPED, cache_dir()):
            path = folder / f"arm_{key}.py"
            if path.exists() and (folder == SHIPPED or digest_of(path) == generator_digest()):
                _LOADED[key] = _import(path)
                break
    return _LOADED[key]


def _symbols(sp, spec: karm.ArmSpec):
    """ArmScalars of sympy symbols (structural zeros stay 0.0) and the names used."""

    def entries(name, flags):
        if isinstance(flags, bool):
            return sp.Symbol(name) if flags else 0.0
        return tuple(entries(f"{name}_{i}", f) for i, f in enumerate(flags))

    n = spec.n_joints
    return karm.ArmScalars(
        origin=entries("o", spec.flags("joint_origin")), com=entries("c", spec.flags("link_com")),
        inertia=entries("I", spec.flags("link_inertia")), mass=tuple(sp.Symbol(f"m_{i}") for i in range(n)),
        tool=entries("t", spec.flags("tool")), payload=sp.Symbol("xi"), gravity=entries("g", spec.flags("gravity")),
    )  # fmt: skip


class _Angles:
    """sin and cos of integer combinations of the joint angles q, in terms of sin q_i and
    cos q_i: `of(f)` gives f (a sympy sin or cos) as a symbol; `basic` lists the
    (symbol, sin/cos q_i) to evaluate, `derived` the (symbol, expression) that follow
    in order (angle addition; double angles). A sin or cos of any other argument is
    evaluated as it is."""

    def __init__(self, sp, q):
        self.sp, self.q = sp, tuple(q)
        self.basic, self.derived, self._memo = [], [], {}

    def _coefficients(self, arg):
        sp = self.sp
        try:
            poly = sp.Poly(arg, *self.q)
        except sp.PolynomialError:
            return None
        coeffs = [poly.coeff_monomial(v) for v in self.q]
        if poly.total_degree() != 1 or poly.coeff_monomial(1) != 0 or not all(c.is_integer for c in coeffs):
            return None
        return tuple(int(c) for c in coeffs)

    def _new(self, kind, expr, basic):
        v = self.sp.Symbol(f"{kind}{len(self.basic) + len(self.derived)}")
        (self.basic if basic else self.derived).append((v, expr))
        return v

    def _pair(self, k):
        """(sin, cos) of sum_i k_i q_i as symbols (or 0 and 1)."""
        sp = self.sp
        if not any(k):
            return sp.Integer(0), sp.Integer(1)
        if k in self._memo:
            return self._memo[k]
        first = next(c for c in k if c)
        if first < 0:  # sin(-a) = -sin a, cos(-a) = cos a
            s_, c_ = self._pair(tuple(-c for c in k))
            return -s_, c_
        if sum(map(abs, k)) == 1:
            a = self.q[k.index(1)]
            out = self._new("s", sp.sin(a), True), self._new("c", sp.cos(a), True)
        elif all(c % 2 == 0 for c in k):  # double angle
            s_, c_ = self._pair(tuple(c // 2 for c in k))
            out = self._new("s", 2 * s_ * c_, False), self._new("c", c_**2 - s_**2, False)
        else:  # peel one q_j off: a + b
            j = next(i for i, c in enumerate(k) if c)
            unit = tuple(1 if i == j else 0 for i in range(len(k)))
            (sa, ca), (sb, cb) = self._pair(unit), self._pair(tuple(c - u for c, u in zip(k, unit)))
            out = self._new("s", sa * cb + ca * sb, False), self._new("c", ca * cb - sa * sb, False)
        self._memo[k] = out
        return out

    def of(self, f):
        k = self._coefficients(f.args[0])
        if k is None:
            return self._new("f", f, True)
        s_, c_ = self._pair(k)
        return s_ if isinstance(f, self.sp.sin) else c_


_FIELDS = {"o": "origin", "c": "com", "I": "inertia", "m": "mass", "t": "tool", "g": "gravity"}


def _accessor(name: str) -> str:
    """'o_2_0' -> 'p.origin[2][0]'; 'xi' -> 'p.payload'."""
    if name == "xi":
        return "p.payload"
    head, *idx = name.split("_")
    return f"p.{_FIELDS[head]}" + "".join(f"[{i}]" for i in idx)


def _base_parameters(sp, outputs, state):
    """The outputs as sums of monomials in `state` (sines and cosines, q', q'') whose
    coefficients, polynomials in the arm's parameters, are each one symbol up to a
    rational factor: a parameter itself or a base parameter b_k. Returns the outputs so
    written and the (b_k, coefficient) pairs. The base parameters depend on the arm
    alone, so they are computed once per rollout (`parameters`), not in every RK4 stage
    (the default arm's stage: 412 -> 272 operations)."""
    base = {}

    def symbol(coefficient):
        if coefficient.is_Symbol or coefficient.is_Number:
            return coefficient
        return base.setdefault(coefficient, sp.Symbol(f"b{len(base)}"))

    written = []
    for e in outputs:
        e = sp.expand(e)
        terms = []
        if e != 0:
            for powers, c in sp.Poly(e, *state).terms():
                factor, c = c.as_content_primitive()
                if c.could_extract_minus_sign():
                    factor, c = -factor, -c
                terms.append(factor * symbol(c) * sp.prod([v**k for v, k in zip(state, powers)]))
        written.append(sp.Add(*terms))
    return written, [(v, c) for c, v in base.items()]


def source(spec: karm.ArmSpec) -> str:
    """The closed form's module source (needs sympy)."""
    import sympy as sp
    from sympy.printing.numpy import JaxPrinter

    n = spec.n_joints
    p = _symbols(sp, spec)
    q, qd, qdd = (sp.symbols(f"{v}0:{n}") for v in ("q", "qd", "qdd"))
    rot = karm.rotations(spec, [sp.cos(a) for a in q], [sp.sin(a) for a in q])
    torque = karm.inverse_dynamics(spec, p, rot, qd, qdd, tuple(s.neg(g) for g in p.gravity))
    kin = list(qd) + list(qdd)
    simple = []
    for t in torque:
        poly = sp.Poly(sp.expand(t), *kin)
        terms = [sp.trigsimp(sp.factor_terms(c)) * sp.prod([v**e for v, e in zip(kin, mon)]) for mon, c in poly.terms()]
        simple.append(sp.Add(*terms))
    mass = [[sp.diff(simple[i], qdd[j]) for j in range(i + 1)] for i in range(n)]
    rate = [sum(sp.diff(simple[i], q[k]) * qd[k] + sp.diff(simple[i], qd[k]) * qdd[k] for k in range(n)) for i in range(n)]
    outputs = simple + rate + [m for row in mass for m in row]
    # the sines and cosines (of joint angles, their multiples and sums): only those of single
    # joint angles are evaluated (once, up front), the others follow by angle addition
    trig = sorted({f for e in outputs for f in e.atoms(sp.sin, sp.cos)}, key=sp.default_sort_key)
    angles = _Angles(sp, q)
    trig_exprs = [angles.of(f) for f in trig]
    outputs = [e.xreplace(dict(zip(trig, trig_exprs))) for e in outputs]
    trig_symbols = [v for v, _ in angles.basic] + [v for v, _ in angles.derived]
    outputs, base = _base_parameters(sp, outputs, (*trig_symbols, *kin))
    # nested in q' and q'' (Horner): the default arm's stage 272 -> 212 operations
    outputs = [sp.horner(e, *kin) if e != 0 else e for e in outputs]
    temps, reduced = sp.cse(outputs, symbols=sp.numbered_symbols("z"))
    state = {str(v) for v in (*q, *qd, *qdd, *trig_symbols)}
    # what `terms` takes (base parameters and parameters), then `parameters` computing them
    inputs = sorted({v for e in outputs for v in e.free_symbols if str(v) not in state}, key=str)
    given = dict(base)
    ptemps, preduced = sp.cse([given.get(v, v) for v in inputs], symbols=sp.numbered_symbols("y"))
    found = {v for e in (*preduced, *(e for _, e in ptemps)) for v in e.free_symbols}
    used = sorted({str(v) for v in found} - {str(v) for v, _ in ptemps})
    pr = JaxPrinter()
    arguments = ", ".join(map(str, inputs))  # of `terms`
    lines = [
        f'"""T, h and M of an arm (geometry key {spec_key(spec)}, generator {generator_digest()}),\n'
        'generated by jaxhydro.kernels.symbolic."""',
        "",
        "from jaxhydro.kernels.scalar import materialize, sincos",
        "",
        "",
        "def torque_terms(p, q, qd, qdd):",
        "    return terms(parameters(p), q, qd, qdd)",
        "",
        "",
        "def parameters(p):",
    ]
    lines += [f"    {name} = {_accessor(name)}" for name in used]
    lines += [f"    {y} = {pr.doprint(e)}" for y, e in ptemps]
    lines.append(f"    return ({', '.join(pr.doprint(e) for e in preduced)},)")
    lines += [
        "",
        "",
        "def terms(b, q, qd, qdd):",
        f"    ({arguments},) = b",
        f"    ({', '.join(map(str, q))},) = q",
        f"    ({', '.join(map(str, qd))},) = qd",
        f"    ({', '.join(map(str, qdd))},) = qdd",
    ]
    if angles.basic:  # (sin q_i, cos q_i) pairs, evaluated together
        names = ", ".join(str(v) for v, _ in angles.basic)
        pairs = [angles.basic[k : k + 2] for k in range(0, len(angles.basic), 2)]
        assert all(isinstance(a, sp.sin) and isinstance(b, sp.cos) and a.args == b.args for (_, a), (_, b) in pairs)
        calls = ", ".join(f"*sincos({pr.doprint(a.args[0])})" for (_, a), _ in pairs)
        lines.append(f"    ({names},) = materialize(({calls},))")
    lines += [f"    {v} = {pr.doprint(e)}" for v, e in angles.derived]
    lines += [f"    {z} = {pr.doprint(e)}" for z, e in temps]
    out = [pr.doprint(e) for e in reduced]
    t, h, m = out[:n], out[n : 2 * n], out[2 * n :]
    lower, k = [], 0
    for i in range(n):
        lower.append(m[k : k + i + 1])
        k += i + 1
    full = [[lower[i][j] if j <= i else lower[j][i] for j in range(n)] for i in range(n)]
    lines.append(f"    torque = ({', '.join(t)},)")
    lines.append(f"    rate = ({', '.join(h)},)")
    lines.append("    mass = (" + ", ".join("(" + ", ".join(r) + ",)" for r in full) + ",)")
    lines.append("    return torque, rate, mass")
    if any("jax.numpy." in line for line in lines):  # the printer's functions (sqrt...) need it
        lines[2:2] = ["import jax.numpy", ""]
    return "\n".join(lines) + "\n"


def generate(spec: karm.ArmSpec, folder: pathlib.Path | None = None) -> pathlib.Path:
    """Generate the closed form for `spec` into `folder` (default: the user cache) and load it."""
    folder = pathlib.Path(folder) if folder is not None else cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"arm_{spec_key(spec)}.py"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(source(spec))
    tmp.replace(path)
    _LOADED[spec_key(spec)] = _import(path)
    return path


if __name__ == "__main__":  # regenerate the shipped closed form of the default arm
    from ..plant import default_plant

    plant = default_plant()
    print(generate(karm.ArmSpec.from_arm(plant.arm, plant.gravity), SHIPPED))
