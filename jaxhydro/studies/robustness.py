"""The whole robustness study behind `jaxhydro montecarlo`: Monte Carlo, then the
worst case by gradient and the sensitivity ranking, then the figures.

Writes into `out` (besides the Monte Carlo's chunks and samples.csv): summary.json
(with "worst_case" and "sensitivity" per controller studied by gradient), envelope.npz,
fig_envelope.png, fig_hist_max_error.png, fig_error_vs_payload.png and
fig_sensitivity_<controller>.png.
"""

from __future__ import annotations

import json
import os
import pathlib

import jax
import numpy as np

from .. import plotting
from .._checks import check_output_folder
from ..rollout import Status
from . import montecarlo, worstcase


def _params(values, i):
    return {n: (np.asarray(v[i]).tolist() if np.ndim(v[i]) else float(v[i])) for n, v in values.items()}


def gradient_studies(plant, controller, reference, uncertainty, mc: montecarlo.MonteCarloResult, name: str, *,
                     starts=4, steps=20, learning_rate=0.05, sensitivity_batch=32, objective="max", vertices=64,
                     progress=True, log=print) -> dict:  # fmt: skip
    """Worst case and the sensitivity ranking over `sensitivity_batch` finished samples.

    The worst case: the `starts` worst of the candidates, the `starts` worst Monte Carlo
    samples of controller `name` and up to `vertices` vertices of the uncertainty box
    (`Uncertainty.vertices`: a robust worst case often sits at a corner, which random
    samples rarely reach), each scored by the gradient program once, are the starts of
    the projected ascent. Its rollouts count the candidates' scoring too."""
    m = mc.metrics[name]
    cfg = mc.summary
    ro = worstcase.gradient_rollout(plant, controller, reference, uncertainty, cfg["t_final"], cfg["dt"],
                                    batch=max(starts + vertices, sensitivity_batch))  # the most scored at once
    ok = m["status"] == Status.FINISHED
    score = (m["max_error"] if objective == "max" else m["rms_error"]).max(axis=1)
    order = np.flatnonzero(ok)[np.argsort(-score[ok])]
    draws = uncertainty.draws_of(mc.values, plant)
    out = {}
    if starts and order.size:
        pick = order[:starts]
        corners = uncertainty.vertices(plant, vertices) if vertices else {n: v[:0] for n, v in draws.items()}
        n_corners = len(next(iter(corners.values())))
        cand = {n: np.concatenate([v[pick], corners[n]]) for n, v in draws.items()}
        n_cand = pick.size + n_corners
        chosen, start_draws = worstcase.best_starts(ro, uncertainty, cand, pick.size, objective)
        log(f"  worst case by gradient ({name}): the {pick.size} worst samples and {n_corners} vertices scored, "
            f"{chosen.size} starts x {steps} steps")  # fmt: skip
        wc = worstcase.worst_case(ro, uncertainty, start_draws, objective=objective,
                                  steps=steps, learning_rate=learning_rate, progress=progress)  # fmt: skip
        best = int(np.argmax(wc["objective"]))
        start_of = lambda i: (f"sample {int(pick[i])}" if i < pick.size else f"vertex {int(i - pick.size)}")
        out["worst_case"] = dict(
            objective=f"worst_joint_{objective}_error_rad", found=float(wc["objective"][best]),
            worst_sampled=float(score[order[0]]), found_parameters=_params(wc["values"], best),
            worst_sampled_parameters=_params(mc.values, int(order[0])), start_samples=pick.tolist(),
            vertices_scored=n_corners, starts=[start_of(int(i)) for i in chosen],
            per_start=wc["objective"].tolist(), gradient_evaluations=wc["gradient_evaluations"] + n_cand,
            rollouts=wc["rollouts"] + n_cand, wall_s=wc["wall_s"], steps=steps,
            learning_rate=learning_rate,
        )  # fmt: skip
    if sensitivity_batch and ok.any():
        pick = np.flatnonzero(ok)[:sensitivity_batch]
        log(f"  sensitivity of the mean RMS error ({name}): one gradient over {pick.size} samples")
        out["sensitivity"] = worstcase.sensitivity(ro, uncertainty, {n: v[pick] for n, v in draws.items()})
    return out


def figures(mc: montecarlo.MonteCarloResult, out: pathlib.Path, gradient: dict) -> list[pathlib.Path]:
    ok = {c: m["status"] == Status.FINISHED for c, m in mc.metrics.items()}
    bands = {c: montecarlo.envelope(m) for c, m in mc.metrics.items()}
    np.savez(out / "envelope.npz", t=mc.t_envelope, **{f"{c}/q05_q50_q95": b for c, b in bands.items()})
    paths = [out / "fig_envelope.png", out / "fig_hist_max_error.png"]
    plotting.error_envelopes(mc.t_envelope, bands, paths[0],
                             f"Tracking error over {mc.summary['n_samples']} sampled plants")  # fmt: skip
    worst = {c: m["max_error"].max(axis=1)[ok[c]] for c, m in mc.metrics.items()}
    plotting.histograms(worst, paths[1], title="Worst-joint max error per sample")
    if "payload" in mc.values:
        paths.append(out / "fig_error_vs_payload.png")
        points = {c: (mc.values["payload"][ok[c]], v) for c, v in worst.items()}
        plotting.scatter(points, paths[-1], title="Worst-joint max error against payload")
    for c, g in gradient.items():
        rows = g.get("sensitivity")
        if rows:
            paths.append(out / f"fig_sensitivity_{c}.png")
            labels = [r["parameter"] + (f"[{r['joint']}]" if r["joint"] else "") for r in rows]
            plotting.bars(labels, [r["effect_rad"] for r in rows], paths[-1],
                          title=f"{c}: sensitivity of the mean worst-joint RMS error")  # fmt: skip
    return paths


def run(plant, controllers: dict, reference, uncertainty, n_samples, *, out, gradient_for=("pismc",),
        starts=4, steps=20, vertices=64, learning_rate=0.05, sensitivity_batch=32, log=print, progress=True,
        **mc_kw) -> dict:  # fmt: skip
    """Monte Carlo into `out`, gradient studies for the controllers in `gradient_for`, figures.

    Arguments:
        plant: the nominal plant (as for `monte_carlo`).
        controllers: name -> a controller designed on it.
        reference: the motion to track.
        uncertainty: the distributions of the sampled parameters.
        n_samples: how many plants.
        out: the study's folder (checked before anything runs).
        gradient_for: the controllers whose worst case and sensitivity are found by gradient
            (names that `controllers` lacks are skipped).
        starts: gradient ascent starts (0: no worst case); see `gradient_studies`.
        steps: ascent steps per start.
        vertices: vertices of the uncertainty box scored as candidate starts.
        learning_rate: the ascent's step, as a fraction of each parameter's box.
        sensitivity_batch: finished samples the sensitivity averages over (0: none).
        log: where progress lines go.
        progress: show progress bars.
        **mc_kw: `monte_carlo`'s other keyword arguments (seed, chunk, resume, t_final, ...).

    Returns:
        The summary (also written to out/summary.json). Every setting is checked before
        the Monte Carlo starts.
    """
    check_output_folder(out)
    for name, v, least in (("starts", starts, 0), ("steps", steps, 1), ("vertices", vertices, 0),
                           ("sensitivity_batch", sensitivity_batch, 0)):  # fmt: skip
        if not isinstance(v, (int, np.integer)) or v < least:
            raise ValueError(f"worst case: {name} must be an integer >= {least}, got {v!r}")
    if not learning_rate > 0:
        raise ValueError(f"worst case: learning_rate must be > 0, got {learning_rate!r}")
    mc = montecarlo.monte_carlo(plant, controllers, reference, uncertainty, n_samples, out=out, progress=progress,
                                **mc_kw)  # fmt: skip
    out = pathlib.Path(out)
    gradient = {}
    if jax.process_index() == 0:
        for c in gradient_for:
            if c in controllers:
                gradient[c] = gradient_studies(plant, controllers[c], reference, uncertainty, mc, c, starts=starts,
                                               steps=steps, vertices=vertices, learning_rate=learning_rate,
                                               sensitivity_batch=sensitivity_batch, progress=progress, log=log)  # fmt: skip
                mc.summary["controllers"][c].update(gradient[c])
        mc.summary["figures"] = [p.name for p in figures(mc, out, gradient)]
        tmp = out / "summary.tmp"
        tmp.write_text(json.dumps(mc.summary, indent=1))
        os.replace(tmp, out / "summary.json")
    return mc.summary


def table(summary: dict) -> str:
    """A short terminal table of a summary."""
    head = f"{'controller':<10}{'finished':>9}{'failed':>7}{'rejected':>9}{'chatter':>8}{'max err median':>16}" \
           f"{'q99':>9}{'max':>9}{'rms err median':>16}   (mrad)"  # fmt: skip
    lines = [head, "-" * len(head)]
    for c, s in summary["controllers"].items():
        mx, rms = s["worst_joint_max_error_rad"], s["worst_joint_rms_error_rad"]
        f = lambda v: f"{1e3 * v:.3f}" if v is not None else "-"
        rejected = s.get("failures", {}).get("rejected", 0)  # parameters out of range: never simulated
        lines.append(f"{c:<10}{s['n_finished']:>9}{s['n_failed'] - rejected:>7}{rejected:>9}{s['n_chattering']:>8}"
                     f"{f(mx['q50']):>16}{f(mx['q99']):>9}{f(mx['max']):>9}{f(rms['q50']):>16}")  # fmt: skip
        wc = s.get("worst_case")
        if wc:
            lines.append(f"{'':<10}worst case by gradient: {1e3 * wc['found']:.3f} mrad ({wc['rollouts']} rollouts) "
                         f"against the worst sample's {1e3 * wc['worst_sampled']:.3f} mrad")  # fmt: skip
    tps, timing = summary.get("trajectories_per_s"), summary.get("timing") or {}
    lines.append(f"{summary['n_samples']} samples, {summary['wall_s']:.1f} s, "
                 f"{tps:.0f} trajectories/s" if tps else f"{summary['n_samples']} samples (all resumed from disk)")  # fmt: skip
    if tps and timing.get("steady_trajectories_per_s"):
        lines[-1] += (f" (tracing {timing['trace_s']:.1f} s, the first chunk with compilation "
                      f"{timing['first_chunk_s']:.1f} s, then {timing['steady_trajectories_per_s']:.0f} trajectories/s)")
    return "\n".join(lines)
