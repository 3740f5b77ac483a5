"""Nested models, the swarm-alone gap and the lag's certificate on three reference data sets.

Usage: ``python bench/bench_nesting.py [--threads N]``. The data sets are made by the reference
simulator (``model/reference.py``) at TruckSim's 0.025 s interval: the nine reference runs; the
same on a 3 deg uphill grade with 2 % sensor noise; and the second vehicle
(``model.reference_params.SECOND_VEHICLE_PARAMS``: a 2 MN/m fifth wheel, a 6.5 t trailer tare)
with 1 % noise. Every model is fitted at default settings with seed 1, no comparison and no
cross-validation (what ``hitchfit fit DIR --compare none --no-cross-validation --seed 1`` does).

Printed per data set and load case: the costs of ``velocity``, ``lagged`` and ``two-mode`` with
the ratio of each nonlinear or larger model's cost to ``velocity``'s (never above 1 by
construction), the swarm alone's gap to the least-squares optimum for the linear models (%),
and what the lag's certificate grid says (its best point's cost over the fit's; >= 1 when no grid
point beats the fit).
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from _benchutil import limit_blas_threads

limit_blas_threads()

from model.formats import expand_inputs, read_run  # noqa: E402
from model.reference import generate_dataset  # noqa: E402
from model.reference_params import SECOND_VEHICLE_PARAMS, SECOND_VEHICLE_TARE_KG  # noqa: E402
from optim.fit import FitOptions, fit_runs  # noqa: E402

DATASETS = {
    "reference": {},
    "noise 2 %, grade 3 deg": {"noise": 0.02, "grade_deg": 3.0, "seed": 2},
    "second vehicle, noise 1 %": {"params": SECOND_VEHICLE_PARAMS,
                                  "tare_kg": SECOND_VEHICLE_TARE_KG, "noise": 0.01, "seed": 1},
}
MODELS = ("velocity", "legacy", "two-mode", "lagged")


def main() -> int:
    with tempfile.TemporaryDirectory() as tmp:
        for label, kwargs in DATASETS.items():
            out = Path(tmp) / label.replace(" ", "_").replace(",", "").replace("%", "pct")
            out.mkdir()
            generate_dataset(out, fmt="csv-native", interval_s=0.025, **kwargs)
            runs = [read_run(p, **kw) for p, kw in expand_inputs([out])]
            reps = {m: fit_runs(runs, FitOptions(model=m, compare=(), cross_validate=False,
                                                 seed=1)) for m in MODELS}
            print(f"\n{label}")
            print(f"{'payload':>8} {'velocity N':>11} {'lagged N':>10} {'two-mode N':>11} "
                  f"{'lag/vel':>8} {'2m/vel':>7} {'gap vel %':>10} {'gap leg %':>10} "
                  f"{'gap 2m %':>9} {'grid/fit':>9} {'tau ms':>7} {'zeta':>5}")
            for i, v in enumerate(reps["velocity"].load_cases):
                lg, tm = reps["lagged"].load_cases[i], reps["two-mode"].load_cases[i]
                leg = reps["legacy"].load_cases[i]
                cert = lg.certificate
                print(f"{v.payload_kg / 1000:7.0f}t {v.cost_rms_N:11.2f} {lg.cost_rms_N:10.2f} "
                      f"{tm.cost_rms_N:11.2f} {lg.cost_rms_N / v.cost_rms_N:8.4f} "
                      f"{tm.cost_rms_N / v.cost_rms_N:7.4f} {v.pso_oracle_gap_pct:10.2g} "
                      f"{leg.pso_oracle_gap_pct:10.2g} {tm.pso_oracle_gap_pct:9.2g} "
                      f"{cert['best_cost_rms_N'] / lg.cost_rms_N:9.4f} "
                      f"{lg.parameters['tau'] * 1e3:7.2f} {lg.parameters['zeta']:5.2f}"
                      + ("  (refined from the grid)" if cert.get("refined_from_grid") else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
