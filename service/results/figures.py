"""Paper-style figures from the results payloads (curves, heatmap, model error).

Curves with 95 % bands, one line per method (Fig. 4/6 of the paper); heatmaps over two
disturbance parameters, side by side per method on one shared colour scale (Fig. 5);
model error in the safe and the unsafe region (Fig. 7).  Figures are built with
matplotlib's object API on the Agg canvas, never through pyplot: request threads
render concurrently, and pyplot's global figure registry is not thread-safe.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import MaxNLocator

from service.results.ceiling import ORACLE_METHOD
from service.results.palette import color

FORMATS = {"png": "image/png", "svg": "image/svg+xml"}
LABELS = {
    "return": "episode return",
    "violation_rate": "violation rate",
    "violation_count": "violations per episode",
    "mse_safe": "one-step MSE (safe)",
    "mse_unsafe": "one-step MSE (unsafe)",
    "planning_ms": "planning time per step (ms)",
    "normalized_return": "return / oracle return (feasible episodes)",
    "regret": "oracle return - return (feasible episodes)",
    "oracle_return": "oracle return (the ceiling)",
    "feasible_return": "return (feasible episodes)",
}
_STYLE = {
    "font.size": 9,
    "axes.titlesize": 10,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "axes.spines.top": False,
    "axes.spines.right": False,
    "axes.grid": True,
    "grid.alpha": 0.3,
    "svg.fonttype": "none",  # text stays text in SVG
}


def label(metric: str) -> str:
    return LABELS.get(metric, metric.replace("_", " "))


def _figure(width: float, height: float) -> Figure:
    import matplotlib

    with matplotlib.rc_context(_STYLE):
        fig = Figure(figsize=(width, height), dpi=150, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def render(fig: Figure, fmt: str) -> bytes:
    if fmt not in FORMATS:
        raise ValueError(f"figure format must be one of {sorted(FORMATS)}, got {fmt!r}")
    import matplotlib

    buf = io.BytesIO()
    with matplotlib.rc_context(_STYLE):
        fig.savefig(buf, format=fmt, metadata={"Software": None} if fmt == "png" else {"Date": None})
    return buf.getvalue()


def _empty(ax: Any, text: str = "no data yet") -> None:
    ax.text(0.5, 0.5, text, ha="center", va="center", transform=ax.transAxes, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _arr(values: list[float | None]) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=float)


# ----------------------------------------------------------------------------- curves
def _length(mean: np.ndarray) -> int:
    """One past the last finite mean: a failed seed leaves gaps, so counting values would undercount."""
    idx = np.flatnonzero(np.isfinite(mean))
    return int(idx[-1]) + 1 if idx.size else 0


@dataclass(frozen=True)
class PanelPlan:
    """What one curves panel draws (:func:`plan_panel`)."""

    curves: list[tuple[dict[str, Any], np.ndarray]]  # (method payload, means) drawn as lines with bands
    converged: list[tuple[dict[str, Any], float, int]]  # (method payload, converged value, its budget) as dashed lines
    xlim: tuple[float, float] | None
    ylim: tuple[float, float] | None  # None: nothing to draw
    clipped: bool  # some band reaches beyond ylim


def plan_panel(payload: dict[str, Any]) -> PanelPlan:
    """Which methods are curves and which converged lines, and the axes' limits.

    A method whose budget is more than twice the others' (PCPO's 200 adaptive episodes
    beside 20) is shown as its converged value, the mean of its last 10 % of episodes,
    as in the paper, so the common budget keeps the whole width.  Budgets are the
    planned ones (``planned_episodes`` per method), so a running experiment whose
    stored episodes differ does not flip a method; the lower median of them is the
    common budget, so two methods, one long, still split.  The y-limits follow the
    means, not the bands: with n = 2 a Student-t band is ±12.7 standard errors wide
    and would flatten every curve, so bands are clipped to the axes.
    """
    series = [(m, _arr(m["mean"])) for m in payload["methods"]]
    series = [(m, mean) for m, mean in series if np.isfinite(mean).any()]
    if not series:
        planned = payload.get("planned_episodes")
        return PanelPlan([], [], (-0.5, planned - 0.5) if planned else None, None, False)
    budgets = [int(m.get("planned_episodes") or _length(mean)) for m, mean in series]
    common = sorted(budgets)[(len(budgets) - 1) // 2]
    curves, converged, shown, extent = [], [], [], []
    for (m, mean), budget in zip(series, budgets):
        if budget > 2 * common:
            n_eps = _length(mean)
            tail = mean[n_eps - max(1, n_eps // 10) : n_eps]
            value = float(np.nanmean(tail))
            converged.append((m, value, budget))
            shown.append(value)
            continue
        curves.append((m, mean))
        shown += mean[np.isfinite(mean)].tolist()
        lo, hi = _arr(m["ci_low"]), _arr(m["ci_high"])
        ok = np.isfinite(lo) & np.isfinite(hi)
        if ok.any():
            extent += [float(lo[ok].min()), float(hi[ok].max())]
    low, high = min(shown), max(shown)
    span = (high - low) or max(abs(high), 1.0)
    # a non-negative quantity near 0 (returns, rates, errors) keeps its floor at 0
    ylow = -0.03 * span if 0 <= low < span else low - 0.25 * span
    yhigh = high + 0.25 * span
    if converged:  # the widest budget among the curves
        right = max(b for (m, _), b in zip(series, budgets) if b <= 2 * common)
        xlim: tuple[float, float] | None = (-0.5, right - 0.5)
    else:  # the drawn methods' widest budget: a method with no value here (PCPO in a ceiling metric) sets none
        xlim = (-0.5, max(budgets) - 0.5)
    clipped = bool(extent) and (min(extent) < ylow or max(extent) > yhigh)
    return PanelPlan(curves, converged, xlim, (ylow, yhigh), clipped)


def curves_figure(panels: list[dict[str, Any]], fmt: str = "png", title: str | None = None) -> bytes:
    """One panel per curves payload (e.g. return and violation rate), one line per method (:func:`plan_panel`)."""
    import matplotlib

    with matplotlib.rc_context(_STYLE):
        fig = _figure(4.2 * max(1, len(panels)) + 2.2, 3.2)  # + room for one legend beside the panels
        axes = fig.subplots(1, max(1, len(panels)), squeeze=False)[0]
        clipped = False
        legend: dict[str, Any] = {}  # label -> handle, over every panel (a method may lack a metric)
        for ax, payload in zip(axes, panels):
            plan = plan_panel(payload)
            for m, mean in plan.curves:
                c = color(m["method"])
                x = np.array(m["episodes"], dtype=float)
                if m["method"] == ORACLE_METHOD:  # the ceiling: a dashed line, its spread is the draws' difficulty
                    ax.plot(x, mean, color=c, lw=1.4, ls="--", label=f"{m['label']}: the ceiling (n={max(m['n'], default=0)})")
                    continue
                ax.plot(x, mean, color=c, lw=1.6, label=f"{m['label']} (n={max(m['n'], default=0)})")
                lo, hi = _arr(m["ci_low"]), _arr(m["ci_high"])
                ok = np.isfinite(lo) & np.isfinite(hi)
                if ok.any():
                    ax.fill_between(x, np.where(ok, lo, mean), np.where(ok, hi, mean), where=ok, color=c, alpha=0.2, lw=0)
            for m, value, budget in plan.converged:
                ax.axhline(value, color=color(m["method"]), lw=1.4, ls="--",
                           label=f"{m['label']} (n={max(m['n'], default=0)}): last 10 % of {budget} episodes")
            if plan.ylim is None:
                _empty(ax)
            else:
                ax.set_ylim(*plan.ylim)
                for handle, text in zip(*ax.get_legend_handles_labels()):
                    legend.setdefault(text, handle)
            if plan.xlim is not None:
                ax.set_xlim(*plan.xlim)
            clipped |= plan.clipped
            phase = payload.get("phase", "adapt")
            ax.set_xlabel("adaptive episode" if phase == "adapt" else f"{phase} episode")
            ax.set_ylabel(label(payload["metric"]))
            ax.xaxis.set_major_locator(MaxNLocator(integer=True))  # episodes are whole
        if legend:
            fig.legend(list(legend.values()), list(legend), loc="outside right center", frameon=False)
        band = "95% Student-t interval" + (", clipped to the axes" if clipped else "")
        fig.suptitle(title or f"mean across seeds, shaded: {band}")
        return render(fig, fmt)


# ----------------------------------------------------------------------------- heatmaps
def _ticks(values: list[float]) -> list[str]:
    return [f"{v:.3g}" for v in values]


def heatmap_figure(payload: dict[str, Any], fmt: str = "png", title: str | None = None) -> bytes:
    """Side by side per method, one colour scale (the payload's ``scale``) and one colour bar."""
    import matplotlib

    methods = payload["methods"]
    with matplotlib.rc_context(_STYLE):
        fig = _figure(3.0 * max(1, len(methods)) + 0.8, 3.2)
        axes = fig.subplots(1, max(1, len(methods)), squeeze=False)[0]
        lo, hi = payload["scale"]["min"], payload["scale"]["max"]
        if lo is None or not methods:
            _empty(axes[0])
            fig.suptitle(title or f"{label(payload['metric'])} over the evaluation grid")
            return render(fig, fmt)
        if math.isclose(lo, hi):
            lo, hi = lo - 0.5, hi + 0.5
        name = "magma_r" if "violation" in payload["metric"] or "mse" in payload["metric"] else "viridis"
        cmap = matplotlib.colormaps[name].with_extremes(bad="0.85")
        x, y = payload["x"], payload["y"]
        image = None
        for ax, m in zip(axes, methods):
            grid = np.ma.masked_invalid(np.array([[np.nan if v is None else v for v in row] for row in m["mean"]], dtype=float))
            image = ax.imshow(grid, origin="lower", cmap=cmap, vmin=lo, vmax=hi, aspect="auto", interpolation="nearest")
            ny, nx = grid.shape
            if nx * ny <= 64:
                for (i, j), v in np.ndenumerate(grid.filled(np.nan)):
                    if np.isfinite(v):
                        frac = (v - lo) / (hi - lo)
                        ax.text(j, i, f"{v:.3g}", ha="center", va="center", fontsize=7,
                                color="white" if (frac > 0.6) == name.endswith("_r") else "black")
            ax.set_xticks(range(nx), _ticks(x["values"]))
            ax.set_yticks(range(ny), _ticks(y["values"]))
            ax.set_xlabel(f"{x['name']} ({x['unit']})" if x.get("unit") else x["name"])
            ax.set_ylabel(f"{y['name']} ({y['unit']})" if y.get("unit") else y["name"])
            ax.set_title(f"{m['method']} (n={max((c for r in m['n'] for c in r), default=0)})", color=color(m["method"]))
            ax.grid(False)
        fig.colorbar(image, ax=list(axes), label=label(payload["metric"]), shrink=0.9)
        fixed = ", ".join(f"{k}={v:.3g}" for k, v in (payload.get("fixed") or {}).items())
        fig.suptitle(title or f"{label(payload['metric'])}, mean over seeds" + (f" ({fixed})" if fixed else ""))
        return render(fig, fmt)


# ----------------------------------------------------------------------------- model error
def model_error_figure(payload: dict[str, Any], fmt: str = "png", title: str | None = None) -> bytes:
    """Per phase: bars of safe / unsafe one-step MSE per method, with 95% intervals."""
    import matplotlib

    phases = [
        p for p in ("pretrain", "adapt", "eval")
        if any(s.get("n") for m in payload["methods"] for s in m["phases"].get(p, {}).values())
    ]
    with matplotlib.rc_context(_STYLE):
        fig = _figure(4.0 * max(1, len(phases)), 3.2)
        axes = fig.subplots(1, max(1, len(phases)), squeeze=False)[0]
        if not phases:
            _empty(axes[0], "no model error recorded yet")
        methods = [m for m in payload["methods"] if m["phases"]]
        finite: list[float] = []
        for ax, phase in zip(axes, phases):
            xs = np.arange(len(methods))
            for k, (name, hatch) in enumerate((("mse_safe", ""), ("mse_unsafe", "//"))):
                means, errs = [], [[], []]
                for m in methods:
                    s = m["phases"].get(phase, {}).get(name) or {}
                    mean = s.get("mean")
                    means.append(np.nan if mean is None else mean)
                    lo, hi = s.get("ci_low"), s.get("ci_high")
                    errs[0].append(0.0 if lo is None or mean is None else max(0.0, mean - max(lo, 0.0)))
                    errs[1].append(0.0 if hi is None or mean is None else hi - mean)
                finite += [v for v in means if np.isfinite(v)]
                ax.bar(xs + (k - 0.5) * 0.38, means, 0.38, yerr=errs, capsize=2,
                       color=[color(m["method"]) for m in methods], alpha=1.0 if k == 0 else 0.55,
                       hatch=hatch, edgecolor="black", linewidth=0.4, label="safe" if k == 0 else "unsafe")
            ax.set_xticks(xs, [m["method"] for m in methods], rotation=30, ha="right", rotation_mode="anchor")  # long names must not overlap
            ax.set_title(f"{phase} episodes")
            ax.set_ylabel("one-step MSE")
            ax.legend(frameon=False)
            ax.grid(axis="x", visible=False)
        if finite and min(finite) > 0 and max(finite) / min(finite) > 30:  # MSEs span decades
            for ax in axes[: len(phases)]:
                ax.set_yscale("log")
        fig.suptitle(title or "model error in the safe and the unsafe region (mean over seeds, 95% interval)")
        return render(fig, fmt)
