"""`jaxhydro simulate`: one closed-loop run, on the default arm or one's own (`jaxhydro.simulate`)."""

from __future__ import annotations

import sys

from . import options, robot

RUN_CSV = "run.csv"  # t, q_i, q_ref_i, u_i, pl_i: the log format identification reads


def add_parser(sub) -> None:
    s = sub.add_parser(
        "simulate", help="one closed-loop run: figures, run.csv and summary.json",
        description="Simulate one closed-loop run (PISMC or IJC) on the default arm or a URDF arm, the paper's motion "
        "or one's own, the ideal loop or the real one. Writes OUT/run.csv (columns t, q_1..q_N, q_ref_1..q_ref_N, "
        "u_1..u_N in V, pl_1..pl_N in Pa: one row per control period), OUT/summary.json and three figures: the "
        "tracking, the errors, and the inputs beside the load pressures.",
    )  # fmt: skip
    options.add_out(s, "simulate_out", "run.csv, summary.json and the figures")
    s.add_argument("--controller", type=options.controller, default="pismc", help="pismc or ijc (default: %(default)s)")
    options.add_gains(s, "gains file from jaxhydro tune for the controller (default: the gains of docs/model.md)")
    s.add_argument("--payload", type=options.nonnegative, default=0.0, help="payload at the tool, kg (default: 0)")
    options.add_t_final(s)
    options.add_dt(s)
    robot.add_robot(s)
    options.add_loop(s)
    s.set_defaults(func=run)


def _write_csv(path, result) -> None:
    import numpy as np

    n = result.q.shape[-1]
    header = ["t"] + [f"{k}_{i + 1}" for k in ("q", "q_ref", "u", "pl") for i in range(n)]
    data = np.column_stack([np.asarray(a) for a in (result.t, result.q, result.q_ref, result.u, result.load_pressure)])
    np.savetxt(path, data, delimiter=",", header=",".join(header), comments="", fmt="%.10g")


def run(args) -> int:
    import json
    import pathlib

    import numpy as np

    from .. import plotting, simulate
    from ..rollout import Status
    from ..studies import gains as gains_lib
    from ..studies import parameters

    try:
        plant, reference = robot.setup(args, payload=args.payload)
        loop = options.loop_from(args, plant)
        if args.gains is not None and args.gains["controller"] != args.controller:
            raise ValueError(f"--gains holds {args.gains['controller']} gains; --controller is {args.controller}")
        controller = gains_lib.design(args.controller, plant, reference, args.gains)
        truth = loop.apply(parameters.apply(plant, {"payload": args.payload}))
        result = simulate(truth, controller, reference, t_final=args.t_final, dt=args.dt, **loop.options)
    except (ValueError, TypeError) as exc:
        print(f"jaxhydro simulate: {exc}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / RUN_CSV, result)
    s = result.summary
    names = list(plant.arm.names)
    summary = dict(
        controller=args.controller, payload_kg=args.payload, t_final_s=args.t_final, dt_s=args.dt,
        status=Status(int(result.status)).name.lower(), t_stop_s=float(result.t_stop), joints=names,
        max_error_rad=np.asarray(s.max_error).tolist(), rms_error_rad=np.asarray(s.rms_error).tolist(),
        peak_load_pressure_pa=np.asarray(s.peak_load_pressure).tolist(),
        chattering=np.asarray(s.chattering).tolist(), robot=args.robot, base=args.base, tip=args.tip,
        actuators=args.actuators, size_actuators=args.size_actuators,
        trajectory=args.trajectory or ("the paper's motion" if args.robot is None else "40 % of each joint's range"),
    )  # fmt: skip
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    runs = {args.controller.upper(): result}
    title = f"{args.controller.upper()}, payload {args.payload:g} kg"
    plotting.tracking(runs, out / "fig_tracking.png", title)
    plotting.errors(runs, out / "fig_errors.png", title)
    plotting.inputs_and_pressures(runs, out / "fig_inputs.png", title, u_max=float(plant.u_max),
                                  p_supply=float(np.max(plant.actuators.Ps)))  # fmt: skip
    print(f"{summary['status']} at t = {summary['t_stop_s']:.3f} s; max error per joint (mrad): "
          + ", ".join(f"{n} {e * 1e3:.3f}" for n, e in zip(names, summary["max_error_rad"])))  # fmt: skip
    chattering = [n for n, c in zip(names, summary["chattering"]) if c]
    if chattering:
        print(f"the input chatters on {', '.join(chattering)} (summary.json's chattering; fig_inputs.png): slower "
              "poles, a smaller gamma_2 or a slower motion help (docs/guides/tuning.md)")  # fmt: skip
    print(f"written to {out}/ (run.csv, summary.json, fig_tracking.png, fig_errors.png, fig_inputs.png)")
    return 0 if result.status == Status.FINISHED else 1
