"""The load-transfer analysis as a document: its blocks, ``analysis.md``, ``analysis.json``, plots.

:func:`analysis_blocks` is the section the fit report carries too (:mod:`optim.report`); it
renders a :class:`~optim.analysis.LoadTransferAnalysis` or its ``to_dict()`` (a stored report).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from optim import plots as plotting
from optim.analysis import TREND_QUANTITIES, LoadTransferAnalysis
from optim.document import (
    Block,
    Bullets,
    Heading,
    Image,
    Paragraph,
    Table,
    blocks_to_markdown,
    fmt_finite,
    fmt_fix,
    fmt_payload,
)

__all__ = ["analysis_blocks", "render_analysis_markdown", "write_analysis"]


def analysis_blocks(analysis: LoadTransferAnalysis | Mapping[str, Any], *, level: int = 1,
                    plots: Mapping[str, str] | None = None) -> list[Block]:
    """The load-transfer section, from a :class:`~optim.analysis.LoadTransferAnalysis` or its
    :meth:`~optim.analysis.LoadTransferAnalysis.to_dict` (so a stored report re-renders)."""
    d = analysis.to_dict() if isinstance(analysis, LoadTransferAnalysis) else analysis
    plots = plots or {}
    v = d["vehicle"]
    blocks: list[Block] = [
        Heading(level, "Load-transfer analysis"),
        Paragraph(
            f"Semitrailer longitudinal load transfer (thesis Eq. 1) {d['equations']['load_transfer']}, "
            f"with H2 - H1 = {v['H2_m'] - v['H1_m']:.3f} m, B2 + C2 = {v['B2_m'] + v['C2_m']:.3f} m, "
            f"K2 = {v['K2']:g}, m2 = {d['tare_kg']:g} kg tare + payload, grade {d['grade_deg']:g} deg. "
            "F_zh and the trailer axle load follow from Eq. 2-3 (model) and, where the file has "
            "them, from Fz_H and Fz_A3 (measured). Implied K2: the K2 that best explains the "
            "measured F_zh. Load-transfer peaks are magnitudes (the transfer is negative in braking)."),
        Heading(level + 1, "Per run"),
    ]

    def kn(x, digits=1):
        return "n/a" if not fmt_finite(x) else f"{x / 1e3:.{digits}f}"

    def ext(s, key):
        return None if s is None else s[key]

    rows = []
    for r in d["runs"]:
        rows.append((
            r["name"], "n/a" if r["payload_kg"] is None else f"{r['payload_kg'] / 1e3:g}",
            "n/a" if r["speed_kmh"] is None else f"{r['speed_kmh']:g}", r["accel_source"],
            kn(r["peak_abs_hitch_fx_N"]), kn(r["peak_abs_load_transfer_N"]),
            f"{kn(ext(r['hitch_fz_model_N'], 'max'))} / {kn(ext(r['hitch_fz_measured_N'], 'max'))}",
            f"{kn(ext(r['axle_load_model_N'], 'min'))} / {kn(ext(r['axle_load_measured_N'], 'min'))}",
            fmt_fix(r["implied_K2"], 3),
        ))
    blocks.append(Table(
        ("run", "payload (t)", "speed (km/h)", "a_x2 from", "peak |F_xh| (kN)",
         "peak |dW_T2| (kN)", "F_zh max model / measured (kN)",
         "axle load min model / measured (kN)", "implied K2"),
        tuple(rows), "lrrlrrrrr"))
    blocks.append(Heading(level + 1, "Against initial speed"))
    rows = []
    for t in d["trends"]:
        rows.append((fmt_payload(t["payload_kg"]), TREND_QUANTITIES.get(t["quantity"], t["quantity"]),
                     str(t["n"]),
                     "n/a" if t["slope_per_kmh"] is None else f"{t['slope_per_kmh'] / 1e3:.4g}",
                     kn(t["intercept"], 2), fmt_fix(t["r2"], 4),
                     "n/a" if not fmt_finite(t.get("change_pct")) else f"{t['change_pct']:+.3g}",
                     ("n/a" if not fmt_finite(t.get("proportional_change_pct"))
                      else f"{t['proportional_change_pct']:+.3g}"),
                     fmt_fix(t.get("elasticity"), 2)))
    blocks.append(Paragraph(
        "Change: of the trend line from the lowest to the highest speed tested, next to the change "
        "that proportionality to speed would give. Elasticity d ln(value) / d ln(speed): 1 means "
        "in proportion to speed, 0 independent of it."))
    blocks.append(Table(("payload", "quantity", "runs", "slope (kN per km/h)", "intercept (kN)",
                         "R^2", "change (%)", "in proportion (%)", "elasticity"),
                        tuple(rows), "llrrrrrrr"))
    blocks.append(Bullets(tuple(f"{fmt_payload(t['payload_kg'])}: {t['verdict']}" for t in d["trends"])))
    notes = list(d.get("warnings", []))
    for r in d["runs"]:
        notes += [f"{r['name']}: {w}" for w in r.get("warnings", [])]
    if notes:
        blocks += [Heading(level + 1, "Notes"), Bullets(tuple(notes))]
    images = []
    if plotting.PEAKS_VS_SPEED in plots:
        images.append(Image(plotting.PEAKS_VS_SPEED, plots[plotting.PEAKS_VS_SPEED],
                            "peak |F_xh| and peak load transfer against initial speed"))
    for r in d["runs"]:
        name = plotting.load_transfer_plot_name(r["name"])
        if name in plots:
            images.append(Image(name, plots[name], f"load transfer of {r['name']}"))
    if images:
        blocks += [Heading(level + 1, "Plots"), *images]
    return blocks


def render_analysis_markdown(analysis: LoadTransferAnalysis, *, heading_level: int = 1,
                             plots: dict[str, str] | None = None) -> str:
    """Markdown summary of the analysis (the same section the fit report carries).

    Parameters
    ----------
    heading_level
        Level of the top heading.
    plots
        Plot name -> relative path of its PNG, to embed (names of :mod:`optim.plots`).
    """
    return blocks_to_markdown(analysis_blocks(analysis, level=heading_level, plots=plots))


def write_analysis(analysis: LoadTransferAnalysis, out_dir: str | Path,
                   *, plots: bool = True) -> dict[str, Path]:
    """Write ``analysis.json``, ``analysis.md`` and (``plots=True``) ``plots/*.png|svg``.

    The analysis carries every series it plots, so no runs are needed.

    Returns
    -------
    dict
        ``"analysis.json"``, ``"analysis.md"`` and ``"plots/<name>.png"``/``.svg`` -> path.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: dict[str, Path] = {}
    plot_paths: dict[str, str] = {}
    if plots:
        files = plotting.write_analysis_plots(analysis, out / "plots")
        for name, paths in files.items():
            for p in paths:
                written[f"plots/{p.name}"] = p
            plot_paths[name] = f"plots/{name}.png"
    path = out / "analysis.json"
    path.write_text(json.dumps(analysis.to_dict(), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    written["analysis.json"] = path
    path = out / "analysis.md"
    path.write_text(render_analysis_markdown(analysis, plots=plot_paths), encoding="utf-8")
    written["analysis.md"] = path
    return written
