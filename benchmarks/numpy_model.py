"""The same plant, controller and sampled loop in plain NumPy: the baselines.

What a careful engineer writes without JAX: the Newton-Euler recursion
vectorised over the batch, h of (15) by forward-mode dual numbers (exact, like
jax.jvp), a batched linear solve, and the same fixed-step RK4 under a
zero-order hold. `solve_ivp_rollout` is what most people write: scipy's
solve_ivp over each control period, one sample at a time.

Parameters are read from a jaxhydro `Plant` / `PISMC` / `CycloidalReference`,
so both sides simulate exactly the same system; the benchmark checks that the
trajectories agree before it times anything.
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
    """The integrated plant (16) of a jaxhydro Plant, vectorised over a batch (B, ...)."""

    def __init__(self, plant, payload):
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

    def inverse_dynamics(self, q, qd, qdd, gravity):
        """Newton-Euler, batch (B, N); q, qd, qdd may be Duals."""
        n, bshape = self.n, _val(q).shape[:-1]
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
        point = lambda acc, rr: acc + cross(alpha, rr) + cross(omega, cross(omega, rr))
        forces, moments = [], []
        for i in range(n):
            acc = point(acc, origins[i] - prev)
            alpha = alpha + scale(qdd[..., i], axes[i]) + cross(omega, scale(qd[..., i], axes[i]))
            omega = omega + scale(qd[..., i], axes[i])
            rc = matvec(rots[i], self.com[i])
            force = scale(self.mass[i] + 0 * _val(q)[..., 0], point(acc, rc))
            inertia = matmul(matmul(rots[i], self.inertia[i]), transpose(rots[i]))
            moment = matvec(inertia, alpha) + cross(omega, matvec(inertia, omega)) + cross(rc, force)
            if i == n - 1:
                rt = matvec(rots[i], self.tool)
                ft = scale(self.payload, point(acc, rt))
                force, moment = force + ft, moment + cross(rt, ft)
            forces.append(force)
            moments.append(moment)
            prev = origins[i]
        tau = [None] * n
        f_out = n_out = zero
        for i in reversed(range(n)):
            if i + 1 < n:
                n_out = n_out + cross(origins[i + 1] - origins[i], f_out)
            n_out = moments[i] + n_out
            f_out = forces[i] + f_out
            tau[i] = dot(axes[i], n_out)
        return stack(tau)

    def rhs(self, x, u):
        """Xdot (B, 3N) for x (B, 3N), commanded u (B, N)."""
        b = x.shape[0]
        xs = x.reshape(b, self.n, 3)
        thm, thm_d, thm_dd = xs[..., 0], xs[..., 1], xs[..., 2]
        ng = self.n_g
        q, qd, qdd = ng * thm, ng * thm_d, ng * thm_dd
        th = self.inverse_dynamics(Dual(q, qd), Dual(qd, qdd), Dual(qdd, np.zeros_like(qdd)), self.gravity)
        torque, h = th.v, th.d
        zero = np.zeros_like(q)
        m = np.stack(
            [self.inverse_dynamics(q, zero, np.broadcast_to(e, q.shape), np.zeros(3)) for e in np.eye(self.n)], -1
        )
        m = 0.5 * (m + np.swapaxes(m, -1, -2))
        j_tot = np.eye(self.n) * self.Jm + ng[:, None] * m * ng[None, :]
        linear = np.sum(self.a * xs, axis=-1)
        nu = -(self.G * self.Gn / self.Jm) * (self.k * self.Kt * thm**3 + 3 * thm**2 * thm_d)
        p_l = (self.Jm * thm_dd + self.Bm * thm_d + self.G * thm + self.G * self.Gn * thm**3 + ng * torque) / self.Dm
        u = np.clip(u, -self.u_max, self.u_max)
        drop = self.Ps - p_l * np.sign(u)
        kq = self.Cd * self.w * np.sqrt(np.maximum(drop, 0.0) / self.rho)
        bu = self.k * self.Dm * kq * self.Kv / self.Jm * u
        rhs = self.Jm * (linear + bu + self.f * torque + nu) - ng * h
        jerk = np.linalg.solve(j_tot, rhs[..., None])[..., 0]
        return np.stack([thm_d, thm_dd, jerk], -1).reshape(b, -1)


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
