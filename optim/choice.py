"""Honest model choice: which of the fitted and compared models the held-out data prefer.

The in-sample cost always favours the model with more parameters (a nested model can only be
matched or beaten). What tells whether the extra parameters capture something real is the error
on data the fit did not see: leave-one-speed-out, per load case, each fold's parameters fitted
on the other speeds and scored on the held-out runs (their RMS error, N). Every model is scored
on the same folds, so the comparison is paired: for two models the per-fold difference of their
held-out errors, its mean over all folds of all load cases and its standard error
``std(d) / sqrt(n)``. The model with more free parameters pays for itself when it is better by
more than :data:`SIGNIFICANCE` standard errors; otherwise the simpler one is preferred
(``docs/fitting.md``, "Choosing a model").
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

__all__ = ["SIGNIFICANCE", "model_choice"]

SIGNIFICANCE = 2.0
"""Standard errors by which a model with more parameters must lower the held-out error."""


def model_choice(held_out: Mapping[str, Sequence[tuple[str, float]]],
                 n_params: Mapping[str, int]) -> dict[str, Any] | None:
    """Rank models by held-out error and compare them in pairs.

    Parameters
    ----------
    held_out
        Model name -> ``[(fold label, held-out RMS error N), ...]``, the same folds for every
        model (the fold labels must match; folds missing for a model are left out of its pairs).
    n_params
        Model name -> number of free parameters.

    Returns
    -------
    dict or None
        ``None`` with fewer than two models or no folds. Else ``criterion``; ``ranking``
        (best first: ``model``, ``n_params``, ``mean_held_out_rmse_N``, ``folds``); ``pairs``
        (every pair: ``model`` with more parameters, ``against``, ``extra_params``,
        ``mean_difference_N`` = mean of ``error(model) - error(against)``, ``std_error_N``,
        ``n_folds``, ``verdict``); ``preferred`` and ``statement``.
    """
    models = [m for m, folds in held_out.items() if folds]
    if len(models) < 2:
        return None
    errs = {m: dict(held_out[m]) for m in models}
    ranking = sorted(
        ({"model": m, "n_params": int(n_params[m]),
          "mean_held_out_rmse_N": sum(errs[m].values()) / len(errs[m]), "folds": len(errs[m])}
         for m in models),
        key=lambda r: (r["mean_held_out_rmse_N"], r["n_params"]))
    pairs = []
    for i, a in enumerate(models):
        for b in models[i + 1:]:
            big, small = (a, b) if n_params[a] >= n_params[b] else (b, a)
            labels = [k for k in errs[big] if k in errs[small]]
            if not labels:
                continue
            d = [errs[big][k] - errs[small][k] for k in labels]
            mean = sum(d) / len(d)
            se = (math.sqrt(sum((x - mean) ** 2 for x in d) / (len(d) - 1) / len(d))
                  if len(d) > 1 else None)
            extra = int(n_params[big] - n_params[small])
            if se is not None and mean < -SIGNIFICANCE * se:
                verdict = (f"{big} is better on held-out data by {-mean:.4g} ± {se:.3g} N: its "
                           f"{extra} extra parameter(s) pay for themselves")
            elif se is not None and mean > SIGNIFICANCE * se:
                verdict = (f"{small} is better on held-out data by {mean:.4g} ± {se:.3g} N: the "
                           f"{extra} extra parameter(s) of {big} overfit")
            else:
                verdict = (f"no significant held-out difference ({mean:+.4g}"
                           + (f" ± {se:.3g}" if se is not None else ", one fold only")
                           + f" N): the {extra} extra parameter(s) of {big} do not pay for "
                             f"themselves; prefer {small}")
            pairs.append({"model": big, "against": small, "extra_params": extra,
                          "mean_difference_N": mean, "std_error_N": se, "n_folds": len(d),
                          "verdict": verdict})
    # Preferred: start from the simplest and move to a bigger model only when it is
    # significantly better than the current choice on held-out data.
    by_size = sorted(models, key=lambda m: (n_params[m], m))
    preferred = by_size[0]
    for m in by_size[1:]:
        pair = next((p for p in pairs if {p["model"], p["against"]} == {m, preferred}), None)
        if pair is None:
            continue
        se = pair["std_error_N"]
        if (pair["model"] == m and se is not None
                and pair["mean_difference_N"] < -SIGNIFICANCE * se):
            preferred = m
    best = ranking[0]
    statement = (f"the held-out data (leave-one-speed-out, {best['folds']} folds) prefer "
                 f"{preferred}"
                 + ("" if preferred == best["model"] else
                    f"; {best['model']} has the lowest mean held-out error "
                    f"({best['mean_held_out_rmse_N']:.4g} N) but not significantly lower "
                    "than a simpler model's"))
    return {"criterion": "leave-one-speed-out held-out RMS error (N), paired across folds",
            "ranking": ranking, "pairs": pairs, "preferred": preferred, "statement": statement}
