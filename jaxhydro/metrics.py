"""Per-joint performance records of rollouts (the rows of `metrics.json`)."""

from __future__ import annotations

import numpy as np

from .rollout import SimResult, Status


def records(result: SimResult, controller: str, payload_kg: float) -> list[dict]:
    """The per-joint records of a rollout (the rows of `metrics.json`).

    Arguments:
        result: a `SimResult`.
        controller: the controller's name in the records.
        payload_kg: the payload it ran at, kg.

    Returns:
        One dict per joint: controller, payload_kg, joint (from 1), rms_error_rad,
        max_error_rad, rms_u_volt, u_total_variation, peak_load_pressure_pa,
        saturated_fraction and status (its label).
    """
    s = result.summary
    n = np.shape(s.rms_error)[-1]
    return [
        dict(
            controller=controller,
            payload_kg=float(payload_kg),
            joint=j + 1,
            rms_error_rad=float(s.rms_error[j]),
            max_error_rad=float(s.max_error[j]),
            rms_u_volt=float(s.rms_u[j]),
            u_total_variation=float(s.u_total_variation[j]),
            peak_load_pressure_pa=float(s.peak_load_pressure[j]),
            saturated_fraction=float(s.saturated_fraction[j]),
            status=Status.describe(result.status),
        )
        for j in range(n)
    ]


def format_table(rows: list[dict]) -> str:
    """A fixed-width text table of `records` rows.

    Arguments:
        rows: dicts from `records`.

    Returns:
        The table, one line per row under a header.
    """
    head = f"{'controller':<16}{'kg':>5}{'joint':>6}{'rms err rad':>13}{'max err rad':>13}{'rms U V':>9}{'TV(U) V':>11}{'peak P_L MPa':>14}{'sat %':>7}  status"
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['controller']:<16}{r['payload_kg']:>5.0f}{r['joint']:>6d}{r['rms_error_rad']:>13.3e}"
            f"{r['max_error_rad']:>13.3e}{r['rms_u_volt']:>9.3f}{r['u_total_variation']:>11.3g}"
            f"{r['peak_load_pressure_pa'] / 1e6:>14.3f}{100 * r['saturated_fraction']:>7.1f}  {r['status']}"
        )
    return "\n".join(lines)
