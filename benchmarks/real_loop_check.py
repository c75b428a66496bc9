"""python -m benchmarks.real_loop_check: jaxhydro's real loop against the independent NumPy
implementation's converged values (benchmarks/results/real_loop_reference.json, made by
`python -m benchmarks.real_loop_reference`), on the issue's cases.

The default arm and PISMC gains, the paper's 3 s motion at 1 kHz. Each case runs at 8 and 16 RK4
steps per period (converged: the two agree to 0.4 %) and does not stop at the supply pressure
(`pressure_limit=inf`), as the NumPy loop does not. Writes
benchmarks/results/real_loop_check.json: per case the max tracking error per joint (mrad),
the NumPy values, their relative difference (the bar: 5 %) and the guide values quoted with
the cases.
"""

from __future__ import annotations

import json

import numpy as np

import jaxhydro as jh
from jaxhydro.reproduce import PAPER_MOTION

from . import common

W = 2 * np.pi  # rad/s per Hz
CASES = [  # name in the reference file, payload kg, valve, delay, guide values (mrad) or None
    ("valve1_80hz_10kg", 10.0, jh.FirstOrderValve(W * 80), 0, [0.13, 0.92, 0.79]),
    ("valve2_300hz_10kg", 10.0, jh.SecondOrderValve(W * 300, 0.7), 0, [1.25, 0.33, 0.76]),
    ("valve2_150hz_0kg", 0.0, jh.SecondOrderValve(W * 150, 0.7), 0, None),
    ("delay1_10kg", 10.0, None, 1, [0.89, 0.34, 0.77]),
    ("delay2_10kg", 10.0, None, 2, [1.6, 0.97, 0.79]),
    ("valve1_80hz_delay1_5kg", 5.0, jh.FirstOrderValve(W * 80), 1, None),
]
TOLERANCE = 0.05


def main() -> int:
    reference = json.loads((common.RESULTS / "real_loop_reference.json").read_text())
    numpy_cases = {c["name"]: c for c in reference["cases"]}
    ref = jh.CycloidalReference(**PAPER_MOTION)
    ctrl = jh.PISMC.design(jh.default_plant(), ref)
    rows = []
    for name, payload, valve, delay, guide in CASES:
        plant = jh.default_plant(payload, valve=valve)
        errors = {}
        for substeps in (8, 16):
            r = jh.simulate(plant, ctrl, ref, 3.0, delay=delay, substeps=substeps, pressure_limit=np.inf,
                            save_every=3000)  # fmt: skip
            errors[substeps] = 1e3 * np.asarray(r.summary.max_error)
        steps = numpy_cases[name]["substeps"]
        finest = max(steps, key=int)
        numpy_values = np.asarray(steps[finest]["max_error_mrad"])
        rel = np.abs(errors[16] / numpy_values - 1)
        rows.append(dict(case=name, payload_kg=payload, delay=delay, valve=repr(valve),
                         jaxhydro_mrad={str(k): v.tolist() for k, v in errors.items()},
                         numpy_mrad=numpy_values.tolist(), numpy_substeps=int(finest),
                         relative_difference=rel.tolist(), within_bar=bool(np.all(rel <= TOLERANCE)),
                         guide_mrad=guide))  # fmt: skip
        print(f"{name:24s} jaxhydro {np.round(errors[16], 3)}  numpy {np.round(numpy_values, 3)}  "
              f"max rel diff {rel.max():.1e}" + (f"  guide {guide}" if guide else ""), flush=True)
    common.save("real_loop_check", dict(machine=common.machine(), tolerance=TOLERANCE, cases=rows,
                                        command="python -m benchmarks.real_loop_check"))  # fmt: skip
    return 0 if all(r["within_bar"] for r in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
