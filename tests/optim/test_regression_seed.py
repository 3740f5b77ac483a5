"""The fit engine gives the same numbers for the same seed as before its modules were cut apart.

``velocity`` (with ``legacy`` compared) and ``two-mode`` are fitted to the nine reference runs
with a small, fixed-seed swarm; the fitted parameters, the polished and the swarm's costs, and
the compared model's, must match what the engine gave at commit b32380b (recorded with
``fit_runs`` and these options). A change in the order of floating-point operations moves them
by rounding only, hence the relative tolerance; anything else is a change of behaviour.
The lag's parametrisation may change later, so ``lagged`` is not pinned here.

Changed on purpose since: ``two-mode``'s swarm cost (before the polish). Its first restart now
starts with the ``velocity`` optimum among its particles (``two-mode`` with equal sets is
``velocity``), so at this tiny budget its swarm ends just below the velocity optimum instead of
two orders of magnitude above; the polished cost and parameters are unchanged. And
``velocity``'s swarm cost: the linear coefficients' default box now follows the least-squares
optimum (centred on it, +-2|value| + 10 standard errors) instead of the scale rule; at this tiny
budget (15 iterations of 12 particles) the swarm is far from converged either way and its cost
moved both ways (+33 %, +13 %, -26 %); at the default budget it is now within 0.1 % of the
optimum on every test data set. Every polished cost and parameter is unchanged.
"""

from __future__ import annotations

import pytest

from optim.fit import FitOptions, fit_runs

REL = 1e-9
# The costs are sums of squares of residuals thousands of N large; parameters whose estimate
# is nearly zero against their scale get an absolute floor of this fraction of the largest.
ABS_FRACTION = 1e-12

RECORDED = {
    'velocity': {
        10000.0: {
            'cost_rms_N': 2348.2495234214052,
            'pso_cost_rms_N': 39995.18137259301,  # was 29961.33735434784 (bounds)
            'parameters': {'A21': -98.96958773724126, 'A22': -5495.177414872509, 'A23': -7.953439093524382, 'B24': 1.6623385763806604, 'C25': 8190.663122416019, 'O_ff': -158234.7676836059},
            'compare:legacy:cost_rms_N': 2404.9174244013443,
            'compare:legacy:parameters': {'A22': -5439.145334157739, 'A23': -16.15403107493223, 'B24': 1.6249746303433097, 'C25': 10576.46333829657, 'O_ff': -156968.98355703632},
        },
        20000.0: {
            'cost_rms_N': 3189.503419857137,
            'pso_cost_rms_N': 39439.63840257631,  # was 34857.78273013937 (bounds)
            'parameters': {'A21': 176.52709876833063, 'A22': -8779.409442450911, 'A23': 13.355636592788617, 'B24': 0.8365736773373569, 'C25': 11085.948911951748, 'O_ff': -128029.17549324677},
            'compare:legacy:cost_rms_N': 3330.5956841562424,
            'compare:legacy:parameters': {'A22': -9547.966518423256, 'A23': 28.361341936074336, 'B24': 0.7262898962016185, 'C25': 6907.401727831951, 'O_ff': -107664.93835140976},
        },
        30000.0: {
            'cost_rms_N': 3388.7742615044963,
            'pso_cost_rms_N': 54299.20112767022,  # was 73285.2168803626 (bounds)
            'parameters': {'A21': 78.0397201139822, 'A22': -11336.889775637599, 'A23': 6.714812527314322, 'B24': 0.9176304830691621, 'C25': 15235.305594934052, 'O_ff': -185132.3728168116},
            'compare:legacy:cost_rms_N': 3417.9548394288845,
            'compare:legacy:parameters': {'A22': -11624.491923439786, 'A23': 13.330596831809139, 'B24': 0.8969540798003713, 'C25': 13494.15033201898, 'O_ff': -179203.3186579914},
        },
    },
    'two-mode': {
        10000.0: {
            'cost_rms_N': 1753.0787596714156,
            'pso_cost_rms_N': 2346.8625755292733,  # was 293947.36594477744 before nesting
            'parameters': {'A21_brake': -93.08301127363161, 'A22_brake': -559.4806018141251, 'A23_brake': -23.117639594365034, 'B24_brake': 3.062183376793596, 'C25_brake': 38688.83654677367, 'O_ff_brake': -304888.6766305479, 'A21_tow': -560.5508757137372, 'A22_tow': 923.8490643068169, 'A23_tow': 9.161722692953527, 'B24_tow': -0.12682820021217153, 'C25_tow': -38157.75133216173, 'O_ff_tow': 36082.629316505736},
        },
        20000.0: {
            'cost_rms_N': 2380.728455618526,
            'pso_cost_rms_N': 3189.2134462695685,  # was 333079.7577651834 before nesting
            'parameters': {'A21_brake': 163.22975985259032, 'A22_brake': -2044.8832542066025, 'A23_brake': 27.249660961196014, 'B24_brake': 1.9120315652536686, 'C25_brake': 41433.53526602919, 'O_ff_brake': -293259.03280460136, 'A21_tow': -489.80416731790206, 'A22_tow': 2733.929710757123, 'A23_tow': -27.68049797736963, 'B24_tow': 0.08344597168536558, 'C25_tow': -44882.50773966667, 'O_ff_tow': 4805.410611930425},
        },
        30000.0: {
            'cost_rms_N': 2490.4836970371634,
            'pso_cost_rms_N': 3388.331807152362,  # was 439069.40363931307 before nesting
            'parameters': {'A21_brake': 97.33587590191553, 'A22_brake': -3419.775260922574, 'A23_brake': 13.699142159422333, 'B24_brake': 1.8533047107550606, 'C25_brake': 55602.71050679603, 'O_ff_brake': -386058.5039152795, 'A21_tow': -711.0350448169207, 'A22_tow': 42.997578264748164, 'A23_tow': -20.03236621057607, 'B24_tow': -0.14185246373220595, 'C25_tow': -53984.87606645396, 'O_ff_tow': 57569.36365136338},
        },
    },
}

OPTIONS = dict(particles=12, iterations=15, restarts=2, seed=7, cross_validate=False)


@pytest.fixture(scope="module")
def reference_runs(reference_dir):
    from model.formats import expand_inputs, read_run

    return [read_run(path, **kwargs) for path, kwargs in expand_inputs([reference_dir])]


def _close(actual: dict[str, float], expected: dict[str, float], what: str) -> None:
    assert list(actual) == list(expected), what
    scale = max(abs(v) for v in expected.values())
    for k, v in expected.items():
        assert actual[k] == pytest.approx(v, rel=REL, abs=ABS_FRACTION * scale), (what, k)


@pytest.mark.parametrize(("model", "compare"), [("velocity", ("legacy",)), ("two-mode", ())])
def test_same_seed_same_fit(reference_runs, model, compare):
    rep = fit_runs(reference_runs, FitOptions(model=model, compare=compare, **OPTIONS))
    expected = RECORDED[model]
    assert [lc.payload_kg for lc in rep.load_cases] == list(expected)
    for lc, cmp in zip(rep.load_cases, rep.comparison, strict=True):
        rec = expected[lc.payload_kg]
        where = f"{model} at {lc.payload_kg} kg"
        assert lc.cost_rms_N == pytest.approx(rec["cost_rms_N"], rel=REL), where
        assert lc.pso_cost_rms_N == pytest.approx(rec["pso_cost_rms_N"], rel=REL), where
        _close(lc.parameters, rec["parameters"], where)
        for name in compare:
            assert cmp.cost_rms_N[name] == pytest.approx(rec[f"compare:{name}:cost_rms_N"],
                                                         rel=REL), (where, name)
            _close(cmp.parameters[name], rec[f"compare:{name}:parameters"], f"{where}, {name}")
