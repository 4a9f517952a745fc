"""The scaling study's report: its tables (markdown, CSV) and its figure, from the rows of a run.

:mod:`agents.harness.scaling` runs the study and calls these; they read only the rows
(:class:`~agents.harness.scaling.ScalingRow`) and the ladder's outcomes.
"""

from __future__ import annotations

import csv
import dataclasses
import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from agents.harness.summary import Summary

if TYPE_CHECKING:  # the study module imports this one
    from agents.harness.experiments import ScalingStudy
    from agents.harness.scaling import ScalingRow, ScalingValue

__all__ = ["loglog_slope", "scaling_figure", "scaling_markdown", "write_scaling_csv"]


def loglog_slope(xs: Sequence[float], ys: Sequence[float]) -> float:
    """The least-squares slope of ``log y`` against ``log x`` (NaN with fewer than two positive finite points)."""
    pts = [(x, y) for x, y in zip(xs, ys, strict=True) if x > 0 and y > 0 and math.isfinite(x) and math.isfinite(y)]
    if len(pts) < 2 or len({x for x, _ in pts}) < 2:
        return math.nan
    lx, ly = np.log([p[0] for p in pts]), np.log([p[1] for p in pts])
    return float(np.polyfit(lx, ly, 1)[0])


def _base(rows: Sequence[ScalingRow]) -> dict[int, dict[str, ScalingRow]]:
    """The non-ladder rows by value, then method name."""
    out: dict[int, dict[str, ScalingRow]] = {}
    for r in rows:
        if not r.ladder:
            out.setdefault(r.value, {})[r.method] = r
    return out


def _gap(row: ScalingRow | None, ref: ScalingRow | None) -> float:
    """``row``'s cost over safe episodes above ``ref``'s, in % of ``ref``'s (NaN if either is missing)."""
    if row is None or ref is None:
        return math.nan
    return 100.0 * (row.summary.cost_safe - ref.summary.cost_safe) / ref.summary.cost_safe


def _f(value: float, digits: int) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:.{digits}f}"


def _pct(value: float) -> str:
    return "n/a" if not math.isfinite(value) else f"{value:+.1f}"


def _required(v: ScalingValue) -> str:
    if v.required is not None:
        return str(v.required)
    return {"off": "-", "no reference": "n/a"}.get(v.reason, f"> {v.reached} ({v.reason})")


def scaling_markdown(
    rows: Sequence[ScalingRow], ladders: Sequence[ScalingValue], study: ScalingStudy, header: str = ""
) -> str:
    """The study's tables: cost and safety per value, agent time per step, the ladder; the log-log slopes."""
    base = _base(rows)
    names = list(dict.fromkeys(r.method for r in rows if not r.ladder))
    key = study.env_kwarg
    out = [header] if header else []
    cells = " | ".join(f"{m} cost (safe %)" for m in names)
    out += [f"| {key} | nx | episodes | {cells} | MPPI vs GMPC % | MPPI-CBF vs GMPC-CBF % |"]
    out += ["|---|---|---|" + "---|" * len(names) + "---|---|"]
    for value, by in base.items():
        any_row = next(iter(by.values()))
        c = " | ".join(
            f"{_f(by[m].summary.cost_safe, 3)} ({by[m].summary.safety_rate:.0f})" if m in by else "-" for m in names
        )
        gaps = f"{_pct(_gap(by.get('MPPI'), by.get('GMPC')))} | {_pct(_gap(by.get('MPPI-CBF'), by.get('GMPC-CBF')))}"
        out.append(f"| {value} | {any_row.nx} | {any_row.summary.n_episodes} | {c} | {gaps} |")
    out += [
        "",
        f"| {key} | " + " | ".join(f"{m} ms/step" for m in names) + " | filter ms/step | MPPI K to match GMPC |",
    ]
    out += ["|---|" + "---|" * len(names) + "---|---|"]
    outcome = {v.value: v for v in ladders}
    for value, by in base.items():
        t = " | ".join(f"{1e3 * by[m].summary.step_time_median:.1f}" if m in by else "-" for m in names)
        filt = [1e3 * r.summary.filter_time_median for r in by.values() if math.isfinite(r.summary.filter_time_median)]
        f = f"{np.median(filt):.1f}" if filt else "-"
        k = _required(outcome[value]) if value in outcome else "-"
        out.append(f"| {value} | {t} | {f} | {k} |")
    rungs = [r for r in rows if r.method == "MPPI" and r.samples is not None]
    if any(r.ladder for r in rungs):
        out += ["", f"| {key} | MPPI K | cost (safe %) | ms/step | vs GMPC % |", "|---|---|---|---|---|"]
        for r in rungs:
            s = r.summary
            gap = _pct(_gap(r, base[r.value].get("GMPC")))
            out.append(
                f"| {r.value} | {r.samples} | {_f(s.cost_safe, 3)} ({s.safety_rate:.0f}) | "
                f"{1e3 * s.step_time_median:.1f} | {gap} |"
            )
    slopes = []
    for m in names:
        pts = [(v, by[m].summary.step_time_median) for v, by in base.items() if m in by]
        slopes.append(f"{m} {_f(loglog_slope([p[0] for p in pts], [p[1] for p in pts]), 2)}")
    out += ["", f"Log-log slope of the median agent time per step against {key}: " + ", ".join(slopes) + "."]
    return "\n".join(out) + "\n"


def write_scaling_csv(path: Path, rows: Sequence[ScalingRow], study: ScalingStudy) -> None:
    """One line per row: value, nx, method, samples, ladder, wall, gap to its GMPC twin in %, every Summary field."""
    base = _base(rows)
    fields = [f.name for f in dataclasses.fields(Summary)]
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow([study.env_kwarg, "nx", "method", "samples", "ladder", "wall_s", "gap_pct", *fields])
        for r in rows:
            twin = base[r.value].get("GMPC-CBF" if r.method.endswith("-CBF") else "GMPC")
            gap = _gap(r, twin) if r.method.startswith("MPPI") else math.nan
            values = [getattr(r.summary, f) for f in fields]
            writer.writerow([r.value, r.nx, r.method, r.samples or "", r.ladder, f"{r.wall:.3f}", gap, *values])


def scaling_figure(
    rows: Sequence[ScalingRow], ladders: Sequence[ScalingValue], study: ScalingStudy, samples: int
) -> Any:
    """Three panels against the value: MPPI's cost gap to GMPC (%), time per step (log-log), required K.

    A panel without data (e.g. the gap of a run without GMPC rows, ``K`` of a run without the
    ladder) says so instead of plotting.
    """
    from matplotlib.figure import Figure

    base = _base(rows)
    values = list(base)
    xs = [float(v) for v in values]
    fig = Figure(figsize=(13.0, 4.0))
    ax_gap, ax_time, ax_k = (fig.add_subplot(1, 3, i) for i in (1, 2, 3))
    series: dict[Any, list[tuple[list[float], list[float], str, str]]] = {ax_gap: [], ax_time: [], ax_k: []}
    for row, ref, style in (("MPPI", "GMPC", "o-"), ("MPPI-CBF", "GMPC-CBF", "s--")):
        series[ax_gap].append(
            (xs, [_gap(base[v].get(row), base[v].get(ref)) for v in values], style, f"{row} vs {ref}")
        )
    top = {v.value: v.reached for v in ladders if v.reached > samples}
    rungs = {(r.value, r.samples): r for r in rows if r.method == "MPPI" and r.ladder}
    gaps = [_gap(rungs[(v, k)], base[v].get("GMPC")) for v, k in top.items()]
    series[ax_gap].append(([float(v) for v in top], gaps, "^:", "MPPI at the ladder's largest K vs GMPC"))
    for m in dict.fromkeys(r.method for r in rows if not r.ladder):
        pts = [(v, 1e3 * base[v][m].summary.step_time_median) for v in values if m in base[v]]
        style = "o-" if "CBF" not in m else "s--"
        series[ax_time].append(([float(p[0]) for p in pts], [p[1] for p in pts], style, m))
    done = [v for v in ladders if v.required is not None]
    open_ = [v for v in ladders if v.required is None and v.reason in ("max_samples", "budget")]
    series[ax_k].append(([float(v.value) for v in done], [float(v.required or 0) for v in done], "o", "matched GMPC"))
    series[ax_k].append(([float(v.value) for v in open_], [float(v.reached) for v in open_], "^", "> K (not matched)"))
    titles = {
        ax_gap: ("cost gap over safe episodes [%]", f"MPPI (K = {samples}) against GMPC", False),
        ax_time: ("median agent time per step [ms]", "time per step (eager, 1 thread)", True),
        ax_k: ("MPPI samples K to match GMPC", f"within {100 * study.match_tolerance:g} % of GMPC's cost", True),
    }
    for ax, lines in series.items():
        ylabel, title, log_y = titles[ax]
        ax.set_ylabel(ylabel)
        ax.set_title(title)
        ax.set_xlabel(study.env_kwarg)
        lines = [(x, y, st, lb) for x, y, st, lb in lines if any(math.isfinite(v) for v in y)]
        if not lines:
            ax.text(0.5, 0.5, "not run", transform=ax.transAxes, ha="center", va="center")
            continue
        for x, y, st, lb in lines:
            ax.plot(x, y, st, label=lb, mfc="none" if st == "^" else None)
        if ax is ax_gap:
            ax.axhline(0.0, color="k", lw=0.8)
        if log_y:
            ax.set_yscale("log")
        ax.set_xscale("log", base=2)
        ax.set_xticks(values, [str(v) for v in values])
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig
