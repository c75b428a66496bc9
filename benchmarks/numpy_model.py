"""The same plant, controller and sampled loop in plain NumPy: the baselines.

What a careful engineer writes without JAX: the Newton-Euler recursion
vectorised over the batch, h of (15) by forward-mode dual numbers (exact, like
jax.jvp), a batched linear solve, and the same fixed-step RK4 under a
zero-order hold. `solve_ivp_rollout` is what most people write: scipy's
solve_ivp over each control period, one sample at a time.

Parameters are read from a jaxhydro `Plant` / `PISMC` / `CycloidalReference`,
so both sides simulate exactly the same system; the benchmark checks that the
trajectories agree before it times anything.

`real_loop` is the loop a real rig runs (docs/model.md 9), built on the same
plant: spool dynamics of the servo valve (ideal, first or second order, the
spool states integrated with the plant in the same RK4 steps), friction on the
motor shaft, a delay of whole control periods, and `substeps` RK4 steps per
control period. Its cases are batched: each sample of the batch has its own
payload, valve, delay and friction, so one call runs a whole table of cases.
`NumpyPlant(..., fast=True)` evaluates the same expressions with a hand-written
cross product and one batched pass for the mass matrix (several times faster;
the baselines keep the default, which is what they time).
"""

from __future__ import annotations

import numpy as np


class Dual:
    """value + eps * tangent, for forward-mode derivatives of NumPy code."""

    __slots__ = ("v", "d")
    __array_ufunc__ = None  # make NumPy arrays defer to our operators

    def __init__(self, v, d):
        self.v, self.d = v, d

    def __add__(self, o):
        return Dual(self.v + o.v, self.d + o.d) if isinstance(o, Dual) else Dual(self.v + o, self.d)

    __radd__ = __add__

    def __neg__(self):
        return Dual(-self.v, -self.d)

    def __sub__(self, o):
        return self + (-o)

    def __rsub__(self, o):
        return (-self) + o

    def __mul__(self, o):
        if isinstance(o, Dual):
            return Dual(self.v * o.v, self.d * o.v + self.v * o.d)
        return Dual(self.v * o, self.d * o)

    __rmul__ = __mul__

    def __getitem__(self, k):
        return Dual(self.v[k], self.d[k])


def _val(x):
    return x.v if isinstance(x, Dual) else x


def _bilinear(f, a, b):
    """f bilinear: derivative f(da, b) + f(a, db)."""
    if isinstance(a, Dual) or isinstance(b, Dual):
        av, bv = _val(a), _val(b)
        d = 0.0
        if isinstance(a, Dual):
            d = d + f(a.d, bv)
        if isinstance(b, Dual):
            d = d + f(av, b.d)
        return Dual(f(av, bv), d)
    return f(a, b)


def matvec(m, v):
    return _bilinear(lambda a, b: np.einsum("...ij,...j->...i", a, b), m, v)


def matmul(a, b):
    return _bilinear(lambda x, y: np.einsum("...ij,...jk->...ik", x, y), a, b)


def cross(a, b):
    return _bilinear(np.cross, a, b)


_NEXT, _PREV = np.array([1, 2, 0]), np.array([2, 0, 1])


def _cross3(a, b):
    """a x b over the last axis, component i = a_(i+1) b_(i+2) - a_(i+2) b_(i+1) (np.cross's
    own formula, without its axis bookkeeping, which dominates on small arrays)."""
    return a[..., _NEXT] * b[..., _PREV] - a[..., _PREV] * b[..., _NEXT]


def fast_cross(a, b):
    return _bilinear(_cross3, a, b)


def dot(a, b):
    return _bilinear(lambda x, y: np.sum(x * y, axis=-1), a, b)


def scale(s, v):  # s (...,), v (..., 3)
    return _bilinear(lambda x, y: x[..., None] * y, s, v)


def sincos(x):
    if isinstance(x, Dual):
        s, c = np.sin(x.v), np.cos(x.v)
        return Dual(s, c * x.d), Dual(c, -s * x.d)
    return np.sin(x), np.cos(x)


class NumpyPlant:
    """The integrated plant (16) of a jaxhydro Plant, vectorised over a batch (B, ...).

    friction: None (none, the paper's plant) or (Tc, v_s, Bf), each broadcastable to
        (B, N): the motor-shaft friction torque F(thm') = Tc tanh(thm' / v_s) + Bf thm'
        (N m, rad/s, N m s/rad), see `friction_torque`.
    fast: evaluate the Newton-Euler recursion with a hand-written cross product and the
        mass matrix in one batched pass (same expressions; the default is what the
        baselines time).
    """

    def __init__(self, plant, payload, friction=None, fast=False):
        a, act = plant.arm, plant.actuators
        f = lambda x: np.asarray(x, dtype=float)
        self.origin, self.rot0, self.axis = f(a.joint_origin), f(a.joint_rotation), f(a.joint_axis)
        self.mass, self.com, self.inertia, self.tool = f(a.link_mass), f(a.link_com), f(a.link_inertia), f(a.tool)
        self.payload = f(payload)  # (B,)
        self.gravity = f(plant.gravity)
        self.n = self.mass.shape[0]
        self.u_max = float(plant.u_max)
        for name in ("beta_e", "Vt", "Dm", "Jm", "Bm", "Kt", "G", "Gn", "n_g", "Cd", "w", "rho", "Ps", "Kv"):
            setattr(self, name, f(getattr(act, name)))
        k = 4 * self.beta_e / self.Vt
        self.k = k
        self.a = f(act.a)  # (N, 3)
        self.f = -k * self.Kt * self.n_g / self.Jm
        # skew matrices of the joint axes, for Rodrigues' formula
        x, y, z = self.axis.T
        o = np.zeros_like(x)
        self.skew = np.stack([np.stack([o, -z, y], -1), np.stack([z, o, -x], -1), np.stack([-y, x, o], -1)], -2)
        self.fast = bool(fast)
        self._cross = fast_cross if fast else cross
        if friction is not None:
            tc, v_s, bf = (f(v) for v in friction)
            if np.any(v_s <= 0):
                raise ValueError("friction: v_s must be > 0")
            friction = (tc, v_s, bf)
        self.friction = friction

    def inverse_dynamics(self, q, qd, qdd, gravity):
        """Newton-Euler, batch (B, N); q, qd, qdd may be Duals."""
        n, bshape = self.n, _val(q).shape[:-1]
        cr = self._cross
        r = np.broadcast_to(np.eye(3), bshape + (3, 3))
        p = np.zeros(bshape + (3,))
        origins, rots, axes = [], [], []
        for i in range(n):
            p = p + matvec(r, self.origin[i])
            r = matmul(r, self.rot0[i])
            axes.append(matvec(r, self.axis[i]))
            s, c = sincos(q[..., i])
            k = self.skew[i]
            rot = np.eye(3) + scale_mat(s, k) + scale_mat(1 - c, k @ k)
            r = matmul(r, rot)
            origins.append(p)
            rots.append(r)
        zero = np.zeros(bshape + (3,))
        omega = alpha = prev = zero
        acc = -gravity + zero
        point = lambda acc, rr: acc + cr(alpha, rr) + cr(omega, cr(omega, rr))
        forces, moments = [], []
        for i in range(n):
            acc = point(acc, origins[i] - prev)
            alpha = alpha + scale(qdd[..., i], axes[i]) + cr(omega, scale(qd[..., i], axes[i]))
            omega = omega + scale(qd[..., i], axes[i])
            rc = matvec(rots[i], self.com[i])
            force = scale(self.mass[i] + 0 * _val(q)[..., 0], point(acc, rc))
            inertia = matmul(matmul(rots[i], self.inertia[i]), transpose(rots[i]))
            moment = matvec(inertia, alpha) + cr(omega, matvec(inertia, omega)) + cr(rc, force)
            if i == n - 1:
                rt = matvec(rots[i], self.tool)
                ft = scale(self.payload, point(acc, rt))
                force, moment = force + ft, moment + cr(rt, ft)
            forces.append(force)
            moments.append(moment)
            prev = origins[i]
        tau = [None] * n
        f_out = n_out = zero
        for i in reversed(range(n)):
            if i + 1 < n:
                n_out = n_out + cr(origins[i + 1] - origins[i], f_out)
            n_out = moments[i] + n_out
            f_out = forces[i] + f_out
            tau[i] = dot(axes[i], n_out)
        return stack(tau)

    def mass_matrix(self, q):
        """M(q) (B, N, N), symmetrised: N passes of the recursion with unit accelerations
        and no gravity (one pass over an (N, B) batch when `fast`)."""
        zero = np.zeros_like(q)
        if self.fast:
            n = self.n
            qs = np.broadcast_to(q, (n,) + q.shape)
            units = np.broadcast_to(np.eye(n)[:, None, :], (n,) + q.shape)
            m = np.moveaxis(self.inverse_dynamics(qs, np.zeros_like(qs), units, np.zeros(3)), 0, -1)
        else:
            m = np.stack(
                [self.inverse_dynamics(q, zero, np.broadcast_to(e, q.shape), np.zeros(3)) for e in np.eye(self.n)], -1
            )
        return 0.5 * (m + np.swapaxes(m, -1, -2))

    def friction_torque(self, thm_d):
        """F(thm') = Tc tanh(thm' / v_s) + Bf thm' and its derivative dF/dthm', (B, N)
        each; zeros without friction."""
        if self.friction is None:
            return np.zeros_like(thm_d), np.zeros_like(thm_d)
        tc, v_s, bf = self.friction
        r = thm_d / v_s
        return tc * np.tanh(r) + bf * thm_d, tc / v_s / np.cosh(r) ** 2 + bf

    def load_pressure(self, x):
        """P_L (B, N) of state x (B, 3N), from the motor equation (docs/model.md 2) with
        the friction torque when there is one."""
        b = x.shape[0]
        xs = x.reshape(b, self.n, 3)
        thm, thm_d, thm_dd = xs[..., 0], xs[..., 1], xs[..., 2]
        ng = self.n_g
        torque = self.inverse_dynamics(ng * thm, ng * thm_d, ng * thm_dd, self.gravity)
        p_l = (self.Jm * thm_dd + self.Bm * thm_d + self.G * thm + self.G * self.Gn * thm**3 + ng * torque) / self.Dm
        if self.friction is not None:
            p_l = p_l + self.friction_torque(thm_d)[0] / self.Dm
        return p_l

    def rhs(self, x, u):
        """Xdot (B, 3N) for x (B, 3N), commanded u (B, N): the paper's static valve, whose
        opening is the saturated command."""
        return self.rhs_opening(x, np.clip(u, -self.u_max, self.u_max))

    def rhs_opening(self, x, u):
        """Xdot (B, 3N) for x (B, 3N) with the spool at opening u (B, N), in volts of
        command (X_v = K_v u), not clipped: the flow law takes u where the paper has U.

        Friction: the motor equation Jm thm'' + Bm thm' + G thm + G Gn thm^3 + n_g T + F(thm')
        = Dm P_L gives P_L an extra F / Dm. Its time derivative, with Dm P_L' = Dm k
        (Kq Xv - Kt P_L - Dm thm') (k = 4 beta_e / Vt) and Kt P_L taken from the motor
        equation, adds -k Kt F - F'(thm') thm'' to Jm thm''', so to `rhs` below (the right
        side of the J_tot solve, in the units of Jm thm''')."""
        b = x.shape[0]
        xs = x.reshape(b, self.n, 3)
        thm, thm_d, thm_dd = xs[..., 0], xs[..., 1], xs[..., 2]
        ng = self.n_g
        q, qd, qdd = ng * thm, ng * thm_d, ng * thm_dd
        th = self.inverse_dynamics(Dual(q, qd), Dual(qd, qdd), Dual(qdd, np.zeros_like(qdd)), self.gravity)
        torque, h = th.v, th.d
        m = self.mass_matrix(q)
        j_tot = np.eye(self.n) * self.Jm + ng[:, None] * m * ng[None, :]
        linear = np.sum(self.a * xs, axis=-1)
        nu = -(self.G * self.Gn / self.Jm) * (self.k * self.Kt * thm**3 + 3 * thm**2 * thm_d)
        p_l = (self.Jm * thm_dd + self.Bm * thm_d + self.G * thm + self.G * self.Gn * thm**3 + ng * torque) / self.Dm
        if self.friction is not None:
            fr, dfr = self.friction_torque(thm_d)
            p_l = p_l + fr / self.Dm
        drop = self.Ps - p_l * np.sign(u)
        kq = self.Cd * self.w * np.sqrt(np.maximum(drop, 0.0) / self.rho)
        bu = self.k * self.Dm * kq * self.Kv / self.Jm * u
        rhs = self.Jm * (linear + bu + self.f * torque + nu) - ng * h
        if self.friction is not None:
            rhs = rhs - self.k * self.Kt * fr - dfr * thm_dd
        jerk = np.linalg.solve(j_tot, rhs[..., None])[..., 0]
        return np.stack([thm_d, thm_dd, jerk], -1).reshape(b, -1)

    def physical_rhs(self, y, u):
        """d/dt of the physical form of docs/model.md 2, states y = [thm, thm', P_L] per
        joint (B, 3N), spool opening u (B, N) in volts, not clipped. The motor equation
        with T = M q'' + (C q' + g) is solved for thm'':
        J_tot thm'' = Dm P_L - Bm thm' - G thm - G Gn thm^3 - n_g T(q, q', 0) - F(thm');
        the load-pressure equation is used as it stands. It shares no step of the
        elimination to the third-order form, so it checks `rhs_opening`."""
        b = y.shape[0]
        ys = y.reshape(b, self.n, 3)
        thm, thm_d, p_l = ys[..., 0], ys[..., 1], ys[..., 2]
        ng = self.n_g
        q, qd = ng * thm, ng * thm_d
        bias = self.inverse_dynamics(q, qd, np.zeros_like(q), self.gravity)
        j_tot = np.eye(self.n) * self.Jm + ng[:, None] * self.mass_matrix(q) * ng[None, :]
        fr = self.friction_torque(thm_d)[0]
        drive = self.Dm * p_l - self.Bm * thm_d - self.G * thm - self.G * self.Gn * thm**3 - ng * bias - fr
        thm_dd = np.linalg.solve(j_tot, drive[..., None])[..., 0]
        kq = self.Cd * self.w * np.sqrt(np.maximum(self.Ps - p_l * np.sign(u), 0.0) / self.rho)
        p_l_d = self.k * (kq * self.Kv * u - self.Kt * p_l - self.Dm * thm_d)
        return np.stack([thm_d, thm_dd, p_l_d], -1).reshape(b, -1)

def scale_mat(s, k):
    return _bilinear(lambda x, y: x[..., None, None] * y, s, k)


def transpose(m):
    return Dual(np.swapaxes(m.v, -1, -2), np.swapaxes(m.d, -1, -2)) if isinstance(m, Dual) else np.swapaxes(m, -1, -2)


def stack(xs):
    if any(isinstance(x, Dual) for x in xs):
        return Dual(np.stack([_val(x) for x in xs], -1), np.stack([x.d if isinstance(x, Dual) else 0 * x for x in xs], -1))
    return np.stack(xs, -1)


class NumpyPISMC:
    """PISMC (37) with boundary-layer switching, trapezoid eta, from a jaxhydro PISMC."""

    def __init__(self, ctrl):
        f = lambda x: np.asarray(x, dtype=float)
        self.n_g, self.a_r, self.c, self.g = f(ctrl.n_g), f(ctrl.a_bar_r), f(ctrl.c), f(ctrl.gammas)
        self.b_inv = np.linalg.inv(f(ctrl.b_bar_r))
        self.cb_inv = np.linalg.inv(f(ctrl.cb))
        self.lgain = f(ctrl.integral_gain)
        self.delta = float(ctrl.switching.width)

    def law(self, x, xd, jd, eta):
        z = x - xd
        omega = (jd - xd @ self.a_r.T) @ self.b_inv.T
        sigma = z @ self.c.T - eta
        nrm = lambda v: np.sqrt(np.sum(v * v, -1, keepdims=True))
        rho = self.g[0] * nrm(z) + self.g[1] * nrm(xd) + self.g[2] * nrm(omega)
        return -(rho * sigma / (nrm(sigma) + self.delta)) @ self.cb_inv.T + omega


def reference(ref, t, n_g):
    """Xd (3N,), thm_d''' (N,) in motor coordinates, as jaxhydro's CycloidalReference."""
    q0, q1, tau = np.asarray(ref.q_start, float), np.asarray(ref.q_goal, float), float(ref.duration)
    d = q1 - q0
    if 0 <= t < tau:
        s = 2 * np.pi * t / tau
        q = q0 + d / (2 * np.pi) * (s - np.sin(s))
        qd, qdd, qddd = d / tau * (1 - np.cos(s)), d * 2 * np.pi / tau**2 * np.sin(s), d * (2 * np.pi) ** 2 / tau**3 * np.cos(s)
    else:
        q, qd, qdd, qddd = (q1 if t >= tau else q0), 0 * d, 0 * d, 0 * d
    return (np.stack([q, qd, qdd], -1) / n_g[:, None]).reshape(-1), qddd / n_g


def _rk4(f, x, dt):
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def _refs(ref, n_g, n_steps, dt):
    return [reference(ref, k * dt, n_g) for k in range(n_steps + 1)]


def numpy_rollout(plant, ctrl, ref, payloads, t_final=3.0, dt=1e-3, delay=0):
    """The sampled loop over a batch of payloads; returns joint angles (S, B, N). With
    `delay`, the command applied in period k is the one computed at sample k - delay (zero
    before the first)."""
    npl, c = NumpyPlant(plant, payloads), NumpyPISMC(ctrl)
    n_steps = int(round(t_final / dt))
    refs = _refs(ref, c.n_g, n_steps, dt)
    b = len(payloads)
    x = np.tile(refs[0][0], (b, 1))
    eta = np.zeros((b, npl.n))
    rate_prev = (x - refs[0][0]) @ c.lgain.T
    qs, pending = [], [np.zeros((b, npl.n))] * delay
    for k in range(n_steps + 1):
        xd, jd = refs[k]
        rate = (x - xd) @ c.lgain.T
        if k:
            eta = eta + 0.5 * dt * (rate_prev + rate)
        rate_prev = rate
        qs.append(npl.n_g * x.reshape(b, npl.n, 3)[..., 0])
        if k == n_steps:
            break
        pending.append(c.law(x, xd, jd, eta))
        u = pending.pop(0)
        x = _rk4(lambda y: npl.rhs(y, u), x, dt)
    return np.stack(qs)


def solve_ivp_rollout(plant, ctrl, ref, payload, t_final=3.0, dt=1e-3, rtol=1e-10, atol=1e-10):
    """One sample: scipy's solve_ivp (RK45) over each control period, same hold and law."""
    from scipy.integrate import solve_ivp

    npl, c = NumpyPlant(plant, np.array([payload])), NumpyPISMC(ctrl)
    n_steps = int(round(t_final / dt))
    refs = _refs(ref, c.n_g, n_steps, dt)
    x = refs[0][0].copy()
    eta = np.zeros(npl.n)
    rate_prev = np.zeros(npl.n)
    qs = []
    for k in range(n_steps + 1):
        xd, jd = refs[k]
        rate = c.lgain @ (x - xd)
        if k:
            eta = eta + 0.5 * dt * (rate_prev + rate)
        rate_prev = rate
        qs.append(npl.n_g * x.reshape(npl.n, 3)[:, 0])
        if k == n_steps:
            break
        u = c.law(x[None], xd[None], jd[None], eta[None])
        sol = solve_ivp(lambda t, y: npl.rhs(y[None], u)[0], (k * dt, (k + 1) * dt), x, method="RK45", rtol=rtol, atol=atol)
        x = sol.y[:, -1]
    return np.stack(qs)


# --- the loop a real rig runs (docs/model.md 9) ---------------------------------------
from dataclasses import dataclass, field  # noqa: E402


@dataclass(frozen=True)
class Valve:
    """Spool dynamics of the servo valve (docs/model.md 9); the spool opening u_v is in
    volts of command (X_v = K_v u_v).

    order 0: ideal (u_v = U, the paper's valve); 1: u_v' = omega (U - u_v);
    2: u_v'' = omega^2 (U - u_v) - 2 zeta omega u_v'. U is the held command after
    saturation; u_v(0) = u_v'(0) = 0; u_v is not clipped. omega in rad/s.
    """

    order: int = 0
    omega: float = float("inf")
    zeta: float = 1.0

    @classmethod
    def first_order(cls, hz):
        return cls(1, 2 * np.pi * hz)

    @classmethod
    def second_order(cls, hz, zeta):
        return cls(2, 2 * np.pi * hz, zeta)

    def as_dict(self):
        kind = ("ideal", "first_order", "second_order")[self.order]
        out = {"kind": kind}
        if self.order:
            out.update(omega_rad_s=self.omega, hz=self.omega / (2 * np.pi))
        if self.order == 2:
            out["zeta"] = self.zeta
        return out


@dataclass(frozen=True)
class LoopCase:
    """One sample of a `real_loop` batch.

    payload: kg. valve: `Valve`. friction: None or (Tc, v_s, Bf) on every motor shaft.
    delay: whole control periods between a measurement and the command it gives.
    delay_on: 'command' (docs/model.md 9: the command applied over [t_k, t_k+1) is the one
        computed from the measurement at t_(k-d); the controller, eta included, runs on
        the current sample every period) or 'measurement' (the controller itself runs
        every period on the measurement of d periods ago, against the current reference,
        and its command acts at once; before the first sample it sees the first one).
    fill: what the valve gets in the first `delay` periods of a command delay: 'zero'
        (docs/model.md 9) or 'first' (the first computed command, repeated).
    eta_rule: how eta advances between samples: 'trapezoid' (jaxhydro's rule),
        'forward' (Euler on the previous sample's rate) or 'backward' (on this one's).
    """

    payload: float = 0.0
    valve: Valve = field(default_factory=Valve)
    friction: tuple | None = None
    delay: int = 0
    delay_on: str = "command"
    fill: str = "zero"
    eta_rule: str = "trapezoid"

    def __post_init__(self):
        if self.delay_on not in ("command", "measurement"):
            raise ValueError(f"delay_on must be 'command' or 'measurement', got {self.delay_on!r}")
        if self.fill not in ("zero", "first"):
            raise ValueError(f"fill must be 'zero' or 'first', got {self.fill!r}")
        if self.eta_rule not in ("trapezoid", "forward", "backward"):
            raise ValueError(f"eta_rule must be 'trapezoid', 'forward' or 'backward', got {self.eta_rule!r}")
        if int(self.delay) != self.delay or self.delay < 0:
            raise ValueError(f"delay must be a whole number of periods >= 0, got {self.delay!r}")


def real_loop(plant, ctrl, ref, cases, t_final=3.0, dt=1e-3, substeps=1, fast=True):
    """The sampled loop of docs/model.md 9 over a batch of `LoopCase`s.

    Every control period: the sample (controller, eta by its rule), then the plant and
    the spool states together over the period by `substeps` RK4 steps under the held,
    saturated command. With an ideal valve, no friction, no delay and the trapezoid
    rule this is `numpy_rollout` exactly.

    A sample whose state turns non-finite is frozen at its last finite state (as the
    rollout freezes a failed run) and its `alive` flag drops from that sample on.

    Returns a dict of arrays over the S = t_final / dt + 1 samples: t (S,), q and
    q_ref (S, B, N) and (S, N) joint angles, p_l (S, B, N) load pressures, u_cmd
    (S, B, N) the command computed at each sample, u_applied (S, B, N) the saturated
    command held over the following period, opening (S, B, N) the spool opening at the
    sample, alive (S, B), and t_nonfinite (B,) the first sample time with a
    non-finite state (nan if none); supply_pressure and u_max, the plant's Ps (N,) and
    U_max.
    """
    cases = list(cases)
    b = len(cases)
    col = lambda v: np.asarray(v, dtype=float)[:, None]
    friction = None
    if any(c.friction is not None for c in cases):
        fr = [c.friction if c.friction is not None else (0.0, 1.0, 0.0) for c in cases]
        friction = tuple(col([f[i] for f in fr]) for i in range(3))
    npl = NumpyPlant(plant, col([c.payload for c in cases])[:, 0], friction=friction, fast=fast)
    c = NumpyPISMC(ctrl)
    n = npl.n
    order = col([cs.valve.order for cs in cases])
    omega = col([cs.valve.omega if cs.valve.order else 0.0 for cs in cases])
    zeta = col([cs.valve.zeta for cs in cases])
    ideal, first, second = order == 0, order == 1, order == 2
    delays = np.array([cs.delay for cs in cases], dtype=int)
    on_command = np.array([cs.delay_on == "command" for cs in cases])
    fill_first = np.array([cs.fill == "first" for cs in cases])[:, None]
    rule = np.array([cs.eta_rule for cs in cases])[:, None]

    n_steps = int(round(t_final / dt))
    refs = _refs(ref, c.n_g, n_steps, dt)
    h = dt / substeps
    nx = 3 * n

    def f(y, u):
        """d/dt [plant state (3N), u_v (N), u_v' (N)] under the held command u (B, N)."""
        x, s1, s2 = y[:, :nx], y[:, nx : nx + n], y[:, nx + n :]
        opening = np.where(ideal, u, s1)
        xdot = npl.rhs_opening(x, opening)
        s1dot = np.where(first, omega * (u - s1), np.where(second, s2, 0.0))
        s2dot = np.where(second, omega**2 * (u - s1) - 2 * zeta * omega * s2, 0.0)
        return np.concatenate([xdot, s1dot, s2dot], -1)

    def rk4(y, u):
        """One RK4 step; rows with a non-finite stage are evaluated on their start state
        (so that the batch's linear solve sees finite numbers) and flagged."""
        bad = np.zeros(b, dtype=bool)

        def stage(z):
            nonlocal bad
            ok = np.isfinite(z).all(-1)
            bad = bad | ~ok
            return f(np.where(ok[:, None], z, y), u)

        k1 = stage(y)
        k2 = stage(y + 0.5 * h * k1)
        k3 = stage(y + 0.5 * h * k2)
        k4 = stage(y + h * k3)
        return y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), bad

    y = np.concatenate([np.tile(refs[0][0], (b, 1)), np.zeros((b, 2 * n))], -1)
    alive = np.ones(b, dtype=bool)
    t_nonfinite = np.full(b, np.nan)
    eta = np.zeros((b, n))
    xs_hist, cmds = [], []
    out = {k: [] for k in ("q", "p_l", "u_cmd", "u_applied", "opening", "alive")}
    rate_prev = None
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        for k in range(n_steps + 1):
            xd, jd = refs[k]
            x = y[:, :nx]
            xs_hist.append(x)
            lag = np.minimum(delays, k) * ~on_command  # measurement delay: the sample seen
            x_seen = np.stack([xs_hist[k - lag[i]][i] for i in range(b)]) if lag.any() else x
            rate = (x_seen - xd) @ c.lgain.T
            if k:
                eta = eta + np.where(
                    rule == "trapezoid",
                    0.5 * dt * (rate_prev + rate),
                    np.where(rule == "forward", dt * rate_prev, dt * rate),
                )
            rate_prev = rate
            u_now = c.law(x_seen, xd, jd, eta)
            cmds.append(u_now)
            # command delay: the command of sample k - d, or the fill before the first
            src = k - delays * on_command
            u = np.stack([cmds[src[i]][i] if src[i] >= 0 else cmds[0][i] for i in range(b)])
            u = np.where((src < 0)[:, None] & ~fill_first, 0.0, u)
            u = np.clip(u, -npl.u_max, npl.u_max)
            out["q"].append(npl.n_g * x.reshape(b, n, 3)[..., 0])
            out["p_l"].append(npl.load_pressure(x))
            out["u_cmd"].append(u_now)
            out["u_applied"].append(u)
            out["opening"].append(np.where(ideal, u, y[:, nx : nx + n]))
            out["alive"].append(alive.copy())
            if k == n_steps:
                break
            y_next = y
            failed = np.zeros(b, dtype=bool)
            for _ in range(substeps):
                y_next, bad = rk4(y_next, u)
                failed |= bad
            failed |= ~np.isfinite(y_next).all(-1)
            newly = failed & alive
            t_nonfinite[newly] = (k + 1) * dt
            alive &= ~failed
            y = np.where(alive[:, None], y_next, y)
    res = {k: np.stack(v) for k, v in out.items()}
    res["t"] = np.arange(n_steps + 1) * dt
    res["q_ref"] = np.stack([r[0].reshape(n, 3)[:, 0] for r in refs]) * c.n_g
    res["t_nonfinite"] = t_nonfinite
    res["supply_pressure"] = npl.Ps
    res["u_max"] = npl.u_max
    return res
