"""Converged reference values for the loop a real rig runs (docs/model.md 9, issue 44).

python -m benchmarks.real_loop_reference [--cases NAME,...] [--groups GROUP,...]
    [--max-substeps 32] [--t-final 3.0] [--skip-jaxhydro] [--skip-sensitivity]
    [--skip-onset] [--skip-friction-check] [--fresh] [--out PATH] [--list]

Every case is the default arm and actuators, the default PISMC design
(`PISMC.design(default_plant(), paper cycloid)`), the paper's cycloid over 3 s, control
every dt = 1 ms, run by the plain-NumPy loop `numpy_model.real_loop` (an implementation
independent of jaxhydro's rollout; it reads only the parameters from jaxhydro). Each case
runs at 1, 2, 4 and 8 RK4 substeps per control period, then further doublings (below).
All selected cases of one substep count run as one batch (the NumPy loop
costs about the same for one sample as for twenty).

Past 8, a case of the issue-44 table runs at twice the last count until two doublings in
a row each moved every joint's max error by at most 0.5 % (a diagnostic case: one), up
to --max-substeps.

The runs are not stopped when |P_L| exceeds the supply pressure (jaxhydro's rollout
stops there, Status.OVERPRESSURE); the first such sample is recorded instead.

Output: benchmarks/results/real_loop_reference.json, rewritten after every batch. Unless
--fresh, a rerun resumes: the runs already in the file of a case whose settings are
unchanged are kept (only the missing substep counts run), and cases not selected are
kept as they are. Schema:
  cases[]: name, group ('issue44': the table of issue 44; 'delay_diagnostics': variants
    of the delay semantics), description, payload_kg, valve {kind, hz, omega_rad_s,
    zeta}, delay, delay_on, fill, eta_rule, friction {Tc, v_s, Bf} or null,
    substeps {"1": run, "2": run, ...}, converged_max_error_mrad, converged_at_substeps
    (the smallest count whose run and every finer one agree with the finest run within
    0.5 % on every joint; null if only the finest run itself does), finest_substeps,
    converged_max_pl_over_ps, converged_first_overpressure_s (the finest run's),
    relative_change_last_doubling (largest over the joints).
  run: max_error_mrad (N,) max |q - q_ref| over all samples of the 3 s (over the finite
    ones where the run went non-finite), t_of_max_error_s (N,), max_pl_over_ps (N,),
    first_overpressure_s (first sample with |P_L| > Ps on any joint, null if none),
    overpressure_s_per_joint (N,), max_error_mrad_until_overpressure (N,) (samples up to
    and including the first overpressure: what a rollout that stops there sees),
    max_abs_u_applied_V (N,), rms_error_mrad (N,), saturated_fraction (N,) of samples with
    |U| >= U_max, tv_u_V (N,) total variation of the applied command,
    u_high_frequency_V (N,) 1/2 sum |U_k - 2 U_(k-1) + U_(k-2)| (jaxhydro's chatter
    measure), t_chatter_onset_s (first sample where that second difference exceeds
    1 V on a joint, null if never), finite, t_nonfinite_s, wall_s, batch.
  sensitivity: each issue44 case at substeps 1 with its payload scaled by 1 +- 1e-9
    (0 kg: + 1e-9 kg twice): max errors and their largest relative change (chaos or not).
  jaxhydro_check: jaxhydro.simulate at 10 kg, delay 0, 1, 2 (substeps 1): its status,
    t_stop, max errors until t_stop, and max |q_jaxhydro - q_numpy| against the
    'command'/'zero'/'trapezoid' NumPy loop up to t_stop.
  overpressure_onset: delay2_10kg and delay2_fill_first_10kg over 0.4 s at substeps 1-16:
    the largest |P_L| / Ps per joint in 0.15-0.25 s (where jaxhydro's delay-2 rollout
    stops), its time, and the first sample over Ps.
  friction_check[]: for the case's friction and a strong one, the third-order plant with
    friction (`NumpyPlant.rhs_opening`) against the physical form
    (`NumpyPlant.physical_rhs`: thm, thm', P_L) from the same state under the same
    open-loop spool opening, both by scipy's DOP853 at rtol 1e-11; and the plant without
    friction against the same physical form (the size of friction's effect).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

from . import numpy_model as nm

RESULTS = os.path.join(os.path.dirname(__file__), "results", "real_loop_reference.json")
COMMAND = "python -m benchmarks.real_loop_reference"
T_FINAL, DT = 3.0, 1e-3
TOL = 0.005  # relative change of a joint's max error that counts as converged
LADDER = (1, 2, 4, 8)
FINAL_DOUBLINGS = {"issue44": 2, "delay_diagnostics": 1}

V = nm.Valve
FRICTION = (0.02, 0.05, 0.0)  # Tc N m, v_s rad/s, Bf N m s/rad
STRONG_FRICTION = (0.5, 0.05, 0.02)  # for the derivation check only: both terms well above its noise


def _case(name, group, description, **kw):
    return name, group, description, nm.LoopCase(**kw)


CASES = [
    _case("ideal_10kg", "issue44", "ideal valve, 10 kg", payload=10.0),
    _case("valve1_80hz_10kg", "issue44", "first-order valve 80 Hz, 10 kg", payload=10.0, valve=V.first_order(80)),
    _case("valve1_40hz_10kg", "issue44", "first-order valve 40 Hz, 10 kg", payload=10.0, valve=V.first_order(40)),
    _case("valve2_300hz_10kg", "issue44", "second-order valve zeta 0.7, 300 Hz, 10 kg", payload=10.0,
          valve=V.second_order(300, 0.7)),
    _case("valve2_80hz_10kg", "issue44", "second-order valve zeta 0.7, 80 Hz, 10 kg", payload=10.0,
          valve=V.second_order(80, 0.7)),
    _case("valve2_150hz_0kg", "issue44", "second-order valve zeta 0.7, 150 Hz, 0 kg", payload=0.0,
          valve=V.second_order(150, 0.7)),
    _case("delay1_10kg", "issue44", "ideal valve, delay 1 period (zero before), 10 kg", payload=10.0, delay=1),
    _case("delay2_10kg", "issue44", "ideal valve, delay 2 periods (zero before), 10 kg", payload=10.0, delay=2),
    _case("delay3_10kg", "issue44", "ideal valve, delay 3 periods (zero before), 10 kg", payload=10.0, delay=3),
    _case("valve1_80hz_delay1_5kg", "issue44", "first-order valve 80 Hz, delay 1, 5 kg", payload=5.0,
          valve=V.first_order(80), delay=1),
    _case("friction_10kg", "issue44", "ideal valve, motor friction Tc 0.02 N m, v_s 0.05 rad/s, Bf 0, 10 kg",
          payload=10.0, friction=FRICTION),
    # the delay semantics: which reading of "delay" gives which numbers
    _case("delay1_fill_first_10kg", "delay_diagnostics", "delay 1, first command repeated before it", payload=10.0,
          delay=1, fill="first"),
    _case("delay2_fill_first_10kg", "delay_diagnostics", "delay 2, first command repeated before it", payload=10.0,
          delay=2, fill="first"),
    _case("delay3_fill_first_10kg", "delay_diagnostics", "delay 3, first command repeated before it", payload=10.0,
          delay=3, fill="first"),
    _case("delay1_eta_forward_10kg", "delay_diagnostics", "delay 1, eta by forward Euler", payload=10.0, delay=1,
          eta_rule="forward"),
    _case("delay1_eta_backward_10kg", "delay_diagnostics", "delay 1, eta by backward Euler", payload=10.0, delay=1,
          eta_rule="backward"),
    _case("delay2_eta_forward_10kg", "delay_diagnostics", "delay 2, eta by forward Euler", payload=10.0, delay=2,
          eta_rule="forward"),
    _case("delay2_eta_backward_10kg", "delay_diagnostics", "delay 2, eta by backward Euler", payload=10.0, delay=2,
          eta_rule="backward"),
    _case("ideal_eta_forward_10kg", "delay_diagnostics", "no delay, eta by forward Euler", payload=10.0,
          eta_rule="forward"),
    _case("delay1_measurement_10kg", "delay_diagnostics",
          "delay 1 on the measurement: the controller runs on the sample of 1 period ago against the current "
          "reference, its command acts at once", payload=10.0, delay=1, delay_on="measurement"),
    _case("delay2_measurement_10kg", "delay_diagnostics", "delay 2 on the measurement (as delay1_measurement)",
          payload=10.0, delay=2, delay_on="measurement"),
]
BY_NAME = {c[0]: c for c in CASES}


def _setup():
    import jaxhydro as jh

    ref = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
    plant = jh.default_plant()
    return jh, plant, jh.PISMC.design(plant, ref), ref


def _none(x):
    return None if x is None or not np.isfinite(x) else float(x)


CHATTER_V = 1.0  # |U_k - 2 U_(k-1) + U_(k-2)| beyond this marks chatter (smooth runs: ~1e-3 V)


def run_stats(res, i):
    """The per-run record of sample i of a `real_loop` result (schema in the module doc)."""
    t, alive = res["t"], res["alive"][:, i]
    live = alive[:, None]
    err = np.where(live, np.abs(res["q"][:, i] - res["q_ref"]), 0.0)
    pl = np.where(live, np.abs(res["p_l"][:, i]) / res["supply_pressure"], 0.0)
    over = pl > 1.0
    per_joint = [float(t[np.argmax(over[:, j])]) if over[:, j].any() else None for j in range(over.shape[1])]
    first = int(np.argmax(over.any(-1))) if over.any() else None
    until = err[: first + 1] if first is not None else err
    u = res["u_applied"][alive, i]
    u_max = res["u_max"]
    second = np.abs(np.diff(u, 2, axis=0))
    chatter = (second > CHATTER_V).any(-1)
    return {
        "max_error_mrad": (err.max(0) * 1e3).tolist(),
        "t_of_max_error_s": t[np.argmax(err, 0)].tolist(),
        "rms_error_mrad": (np.sqrt(np.mean(err[alive] ** 2, 0)) * 1e3).tolist(),
        "max_pl_over_ps": pl.max(0).tolist(),
        "first_overpressure_s": None if first is None else float(t[first]),
        "overpressure_s_per_joint": per_joint,
        "max_error_mrad_until_overpressure": (until.max(0) * 1e3).tolist(),
        "max_abs_u_applied_V": np.abs(u).max(0).tolist(),
        "saturated_fraction": np.mean(np.abs(res["u_cmd"][alive, i]) >= u_max, 0).tolist(),
        "tv_u_V": np.abs(np.diff(u, axis=0)).sum(0).tolist(),
        "u_high_frequency_V": (0.5 * second.sum(0)).tolist(),
        "t_chatter_onset_s": float(t[np.argmax(chatter) + 2]) if chatter.any() else None,
        "finite": bool(alive.all()),
        "t_nonfinite_s": _none(res["t_nonfinite"][i]),
    }


def _rel_change(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))


def convergence(entry):
    """Adds the converged values to a case entry from its runs (see the module doc)."""
    runs = entry["substeps"]
    counts = sorted(int(s) for s in runs)
    finest = runs[str(counts[-1])]
    ok = [_rel_change(runs[str(s)]["max_error_mrad"], finest["max_error_mrad"]) <= TOL for s in counts]
    at = None
    for j in range(len(counts) - 1):  # the smallest count from which every run agrees with the finest
        if all(ok[j:]):
            at = counts[j]
            break
    entry.update(
        finest_substeps=counts[-1],
        converged_at_substeps=at,
        converged_max_error_mrad=finest["max_error_mrad"],
        converged_max_pl_over_ps=finest["max_pl_over_ps"],
        converged_first_overpressure_s=finest["first_overpressure_s"],
        relative_change_last_doubling=(
            _rel_change(runs[str(counts[-2])]["max_error_mrad"], finest["max_error_mrad"]) if len(counts) > 1 else None
        ),
    )
    return entry


def wants(entry, s):
    """Whether a case runs at s substeps: always on the ladder (1, 2, 4, 8); past it, while
    one of the last `FINAL_DOUBLINGS[group]` doublings moved a joint's max error by more
    than TOL (issue44 cases need two quiet doublings in a row, the diagnostics one)."""
    if s <= LADDER[-1]:
        return True
    runs = entry["substeps"]
    k = FINAL_DOUBLINGS[entry["group"]]
    pairs = [(s >> (j + 2), s >> (j + 1)) for j in range(k)]  # (s/4, s/2), (s/8, s/4), ...
    if any(str(a) not in runs or str(b) not in runs for a, b in pairs):
        return False
    return any(_rel_change(runs[str(a)]["max_error_mrad"], runs[str(b)]["max_error_mrad"]) > TOL for a, b in pairs)


def _describe(name):
    _, group, description, c = BY_NAME[name]
    fr = None if c.friction is None else dict(zip(("Tc", "v_s", "Bf"), c.friction))
    return {
        "name": name, "group": group, "description": description, "payload_kg": c.payload,
        "valve": c.valve.as_dict(), "delay": c.delay, "delay_on": c.delay_on, "fill": c.fill,
        "eta_rule": c.eta_rule, "friction": fr, "substeps": {},
    }  # fmt: skip


def _machine():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _write(doc, path):
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(doc, fh, indent=1)
        fh.write("\n")
    os.replace(tmp, path)


def jaxhydro_check(jh, plant, ctrl, ref, t_final):
    """jaxhydro's rollout against the NumPy loop at 10 kg for delay 0, 1, 2 (substeps 1)."""
    plant10 = jh.default_plant(payload=10.0)
    delays = (0, 1, 2)
    res = nm.real_loop(plant, ctrl, ref, [nm.LoopCase(10.0, delay=d) for d in delays], t_final, DT)
    out = []
    for i, d in enumerate(delays):
        r = jh.simulate(plant10, ctrl, ref, t_final, DT, delay=d)
        t = np.asarray(r.t)
        live = t <= float(r.t_stop) + 1e-12
        q = np.asarray(r.q)[live]
        err = np.abs(q - np.asarray(r.q_ref)[live]).max(0)
        pl = np.abs(np.asarray(r.load_pressure)[live]).max(0) / float(plant10.actuators.Ps[0])
        out.append({
            "delay": d, "status": jh.Status(int(r.status)).name, "t_stop_s": float(r.t_stop),
            "max_error_mrad_until_stop": (err * 1e3).tolist(), "max_pl_over_ps_until_stop": pl.tolist(),
            "max_abs_q_diff_vs_numpy_rad": float(np.abs(q - res["q"][: len(q), i]).max()),
        })  # fmt: skip
    return {"payload_kg": 10.0, "substeps": 1, "runs": out}


ONSET_CASES = ("delay2_10kg", "delay2_fill_first_10kg")
ONSET_WINDOW = (0.15, 0.25)  # s: around the sample where jaxhydro's delay-2 rollout stops


def overpressure_onset(plant, ctrl, ref, names=ONSET_CASES, window=ONSET_WINDOW, horizon=0.4,
                       counts=(1, 2, 4, 8, 16)):  # fmt: skip
    """The early load-pressure peak of the delay-2 runs: per substep count, the largest
    |P_L| / Ps per joint within `window` and its sample time, and the first sample
    over Ps in the whole horizon."""
    out = {"window_s": list(window), "horizon_s": horizon, "cases": {n: {} for n in names}}
    w0 = time.perf_counter()
    for s in counts:
        res = nm.real_loop(plant, ctrl, ref, [BY_NAME[n][3] for n in names], horizon, DT, substeps=s)
        t = res["t"]
        inside = (t >= window[0] - 1e-12) & (t <= window[1] + 1e-12)
        for i, name in enumerate(names):
            pl = np.abs(res["p_l"][:, i]) / res["supply_pressure"]
            k = np.argmax(pl[inside], 0)
            over = (pl > 1.0).any(-1)
            out["cases"][name][str(s)] = {
                "max_pl_over_ps_in_window": pl[inside].max(0).tolist(),
                "t_of_max_s": t[inside][k].tolist(),
                "first_overpressure_s": float(t[np.argmax(over)]) if over.any() else None,
            }
    out["wall_s"] = time.perf_counter() - w0
    return out


SENSITIVITY = 1e-9  # relative payload perturbation


def sensitivity(plant, ctrl, ref, names, t_final, substeps=1):
    """Max errors of each case with its payload scaled by 1 -+ SENSITIVITY: a change of the
    same order tells smooth dependence (a value that more substeps can converge) from
    chaos (a change of order one, no converged max error)."""
    cases = []
    for name in names:
        c = BY_NAME[name][3]
        cases += [c] + [dataclasses.replace(c, payload=c.payload * (1 + e) if c.payload else abs(e))
                        for e in (SENSITIVITY, -SENSITIVITY)]  # fmt: skip
    w0 = time.perf_counter()
    res = nm.real_loop(plant, ctrl, ref, cases, t_final, DT, substeps=substeps)
    wall = time.perf_counter() - w0
    out = []
    for j, name in enumerate(names):
        errs = [run_stats(res, 3 * j + k)["max_error_mrad"] for k in range(3)]
        spread = max(_rel_change(e, errs[0]) for e in errs[1:])
        out.append({"name": name, "max_error_mrad": errs, "max_relative_change": spread})
    return {
        "relative_payload_perturbation": SENSITIVITY, "perturbation_of_a_0_kg_payload_kg": SENSITIVITY,
        "substeps": substeps, "order": "base, +perturbation, -perturbation", "runs": out, "wall_s": wall,
    }


def friction_check(plant, friction=FRICTION, horizon=0.2, amplitude=2.0, hz=10.0):
    """The third-order plant with friction against the physical form (module doc)."""
    from scipy.integrate import solve_ivp

    import jaxhydro as jh

    ref = jh.CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)
    third = nm.NumpyPlant(plant, np.array([10.0]), friction=friction, fast=True)
    bare = nm.NumpyPlant(plant, np.array([10.0]), fast=True)
    n = third.n
    x0 = nm.reference(ref, 0.0, third.n_g)[0][None]  # at rest on the reference
    x0 = x0.reshape(1, n, 3)
    x0[..., 1] = np.array([0.3, -0.2, 0.1])  # a moving start: friction's slope enters at once
    x0 = x0.reshape(1, -1)
    p0 = third.load_pressure(x0)
    y0 = np.stack([x0.reshape(1, n, 3)[..., 0], x0.reshape(1, n, 3)[..., 1], p0], -1).reshape(1, -1)
    phase = np.array([0.0, 2.0, 4.0])
    opening = lambda t: amplitude * np.sin(2 * np.pi * hz * t + phase)[None]
    ts = np.linspace(0.0, horizon, 201)
    kw = dict(method="DOP853", rtol=1e-11, atol=1e-12, t_eval=ts)
    w0 = time.perf_counter()
    s3 = solve_ivp(lambda t, x: third.rhs_opening(x[None], opening(t))[0], (0, horizon), x0[0], **kw)
    sp = solve_ivp(lambda t, y: third.physical_rhs(y[None], opening(t))[0], (0, horizon), y0[0], **kw)
    sb = solve_ivp(lambda t, x: bare.rhs_opening(x[None], opening(t))[0], (0, horizon), x0[0], **kw)
    wall = time.perf_counter() - w0
    x3, yp, xb = (s.y.T.reshape(len(ts), n, 3) for s in (s3, sp, sb))
    p3 = third.load_pressure(s3.y.T)
    pb = bare.load_pressure(sb.y.T)
    scale = lambda a: np.abs(a).max(0)
    rel = lambda a, b: (np.abs(a - b).max(0) / scale(b)).tolist()
    return {
        "friction": dict(zip(("Tc", "v_s", "Bf"), friction)), "payload_kg": 10.0, "horizon_s": horizon,
        "open_loop_opening_V": f"{amplitude} sin(2 pi {hz} t + (0, 2, 4))",
        "initial_state": "paper start, thm' = (0.3, -0.2, 0.1) rad/s, P_L from the motor equation",
        "solver": "scipy DOP853 rtol 1e-11 atol 1e-12", "success": bool(s3.success and sp.success and sb.success),
        "velocity_zero_crossings": int(np.sum(np.abs(np.diff(np.sign(yp[:, :, 1]), axis=0)) > 0)),
        "third_order_vs_physical_max_rel_diff": {
            "thm": rel(x3[..., 0] - x3[0, :, 0], yp[..., 0] - yp[0, :, 0]),
            "thm_dot": rel(x3[..., 1], yp[..., 1]), "P_L": rel(p3, yp[..., 2]),
        },
        "without_friction_vs_physical_max_rel_diff": {
            "thm": rel(xb[..., 0] - xb[0, :, 0], yp[..., 0] - yp[0, :, 0]),
            "thm_dot": rel(xb[..., 1], yp[..., 1]), "P_L": rel(pb, yp[..., 2]),
        },
        "note": "thm compared as the displacement from the start; each diff relative to the physical form's max",
        "wall_s": wall,
    }  # fmt: skip


def parse(argv):
    p = argparse.ArgumentParser(prog=COMMAND, description=__doc__.split("\n")[0])
    p.add_argument("--cases", default="", help="comma-separated case names (default: all); see --list")
    p.add_argument("--groups", default="", help="comma-separated groups: issue44, delay_diagnostics")
    p.add_argument("--max-substeps", type=int, default=32, help="largest substep count (default: %(default)s)")
    p.add_argument("--t-final", type=float, default=T_FINAL, help="horizon in s (default: %(default)s)")
    p.add_argument("--skip-jaxhydro", action="store_true", help="skip the comparison with jaxhydro's rollout")
    p.add_argument("--skip-sensitivity", action="store_true", help="skip the payload-perturbation study")
    p.add_argument("--skip-onset", action="store_true", help="skip the delay-2 overpressure-onset study")
    p.add_argument("--skip-friction-check", action="store_true", help="skip the friction derivation check")
    p.add_argument("--fresh", action="store_true", help="discard the cases already in the output file")
    p.add_argument("--list", action="store_true", help="list the cases and exit")
    p.add_argument("--out", default=RESULTS, help="output JSON (default: %(default)s)")
    args = p.parse_args(argv)
    names = [c[0] for c in CASES]
    if args.cases:
        sel = [s for s in args.cases.split(",") if s]
        bad = [s for s in sel if s not in BY_NAME]
        if bad:
            p.error(f"unknown case(s) {bad}; choose from {', '.join(names)}")
        names = sel
    if args.groups:
        groups = {g for g in args.groups.split(",") if g}
        names = [s for s in names if BY_NAME[s][1] in groups]
    if not names and not args.list:
        p.error("no case selected")
    if args.max_substeps < 1:
        p.error("--max-substeps must be >= 1")
    args.names = names
    return args


def main(argv=None):
    args = parse(sys.argv[1:] if argv is None else argv)
    if args.list:
        for name, group, description, _ in CASES:
            print(f"{name:28s} {group:18s} {description}")
        return 0
    jh, plant, ctrl, ref = _setup()
    doc = {}
    if not args.fresh and os.path.exists(args.out):
        with open(args.out) as fh:
            doc = json.load(fh)
    if doc.get("t_final_s", args.t_final) != args.t_final:
        doc = {}  # another horizon: nothing to keep
    old = {c["name"]: c for c in doc.get("cases", [])}
    doc.update(
        machine=_machine(), command=COMMAND, numpy=np.__version__, t_final_s=args.t_final, dt_s=DT,
        tolerance=TOL, controller="jaxhydro.PISMC.design(default_plant(), paper cycloid): default poles, gammas, delta",
        reference="CycloidalReference(q_start=[-0.8, -1.5, -0.5], q_goal=[1.0, 0.2, 1.2], duration=2.0)",
        plant="jaxhydro.default_plant() with each case's payload; runs not stopped at |P_L| > Ps",
    )  # fmt: skip
    entries = {name: _describe(name) for name in args.names}
    for name, e in entries.items():  # resume: the runs of an unchanged case are kept
        prev = old.get(name)
        if prev is not None and all(prev.get(k) == v for k, v in e.items() if k != "substeps"):
            e["substeps"] = dict(prev["substeps"])

    def save():
        merged = dict(old)
        merged.update({k: convergence(v) if v["substeps"] else v for k, v in entries.items()})
        doc["cases"] = [merged[c[0]] for c in CASES if c[0] in merged]
        _write(doc, args.out)

    s = 1
    while s <= args.max_substeps:
        todo = [n for n in args.names if str(s) not in entries[n]["substeps"] and wants(entries[n], s)]
        if todo:
            w0 = time.perf_counter()
            res = nm.real_loop(plant, ctrl, ref, [BY_NAME[n][3] for n in todo], args.t_final, DT, substeps=s)
            wall = time.perf_counter() - w0
            for i, name in enumerate(todo):
                entries[name]["substeps"][str(s)] = dict(run_stats(res, i), wall_s=wall, batch=len(todo))
            save()
            print(f"substeps {s:2d}: {len(todo)} cases in {wall:.0f} s", flush=True)
        s *= 2
    if not args.skip_jaxhydro:
        w0 = time.perf_counter()
        doc["jaxhydro_check"] = jaxhydro_check(jh, plant, ctrl, ref, args.t_final)
        save()
        print(f"jaxhydro check in {time.perf_counter() - w0:.0f} s", flush=True)
    if not args.skip_sensitivity:
        sel = [n for n in args.names if BY_NAME[n][1] == "issue44"]
        if sel:
            doc["sensitivity"] = sensitivity(plant, ctrl, ref, sel, args.t_final)
            save()
            print(f"sensitivity in {doc['sensitivity']['wall_s']:.0f} s", flush=True)
    if not args.skip_onset and all(n in BY_NAME for n in ONSET_CASES):
        doc["overpressure_onset"] = overpressure_onset(plant, ctrl, ref)
        save()
        print(f"overpressure onset in {doc['overpressure_onset']['wall_s']:.0f} s", flush=True)
    if not args.skip_friction_check:
        doc["friction_check"] = []
        for fr in (FRICTION, STRONG_FRICTION):
            doc["friction_check"].append(friction_check(plant, fr))
            save()
            print(f"friction check {fr} in {doc['friction_check'][-1]['wall_s']:.0f} s", flush=True)
    for name in args.names:
        e = entries[name]
        err = " / ".join(f"{v:.3g}" for v in e["converged_max_error_mrad"])
        print(f"{name:28s} {err:24s} at {e['converged_at_substeps']} (finest {e['finest_substeps']})"
              f" P_L/Ps max {max(e['converged_max_pl_over_ps']):.3f}")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
