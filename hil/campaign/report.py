"""What a campaign found: the summary statistics and the figures (PNG) of its table.

- one grid axis: the main metric against the axis, with the paper's value marked, and where the curve
  first reaches it (``crossings``: e.g. the stack limit at which F_x,a reaches 3950 N);
- two grid axes: a heat map of the main metric;
- Monte-Carlo: per grid point, the fraction of stable cases and the percentiles of the metrics, and
  histograms with the percentiles marked.

Main metrics: ramp ``F_x_a_N`` (active) / ``F_x_p_N`` (passive); step ``table2`` (the peak's
magnitude, and before / after); constant and CSV profiles ``q_max_mm``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from hil.campaign.spec import CampaignSpec

__all__ = ["summarise", "write_figures", "main_metric", "PERCENTILES"]

PERCENTILES = (5, 50, 95)


def main_metric(spec: CampaignSpec, mode: str | None = None) -> tuple[str, str, float | None]:
    """(row key, axis label, the paper's value or None) of the campaign's headline metric."""
    from hil.experiments import PAPER

    mode = mode or spec.mode
    if spec.experiment == "ramp":
        if mode == "active":
            return "F_x_a_N", "F_x,a (N): load at the active ramp's stop", PAPER["F_x_a_N"]
        return "F_x_p_N", "F_x,p (N): load at the passive ramp's stop", PAPER["F_x_p_N"]
    if spec.experiment == "step":
        return "table2_peak_abs_mm", "|q_1,y| at the step's peak (mm)", PAPER["table2"][mode][1]
    return "q_max_mm", "largest |q| (mm)", None


def _value(row: dict[str, Any], key: str) -> float | None:
    if key == "table2_peak_abs_mm":
        t2 = row.get("table2")
        return abs(t2[1]) if t2 else None
    v = row.get(key)
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else None


def _pcts(values: list[float]) -> dict[str, float] | None:
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], float)
    if v.size == 0:
        return None
    return {f"p{p}": float(np.percentile(v, p)) for p in PERCENTILES}


def _crossing(xs: list[float], ys: list[float | None], target: float) -> float | None:
    """The first x where the curve reaches ``target`` (linear between the points), None if it never does."""
    pts = [(x, y) for x, y in zip(xs, ys) if y is not None]
    for (x0, y0), (x1, y1) in zip(pts, pts[1:]):
        if y0 >= target:
            return x0
        if y1 >= target:
            return x0 + (target - y0) * (x1 - x0) / (y1 - y0)
    return pts[0][0] if pts and pts[0][1] >= target else None


def _group_key(row: dict[str, Any], axes: list[str]) -> tuple:
    return tuple(row.get(a) for a in axes)


def _order(key: tuple) -> list:
    """Sort grid points by value: numbers as numbers, names as text."""
    return [(0, x, "") if isinstance(x, (int, float)) else (1, 0, str(x)) for x in key]


def summarise(spec: CampaignSpec, rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Statistics of the finished rows (see the module docstring)."""
    done = [r for r in rows if r.get("status") == "done"]
    axes = list(spec.grid)
    key, label, paper = main_metric(spec)
    out: dict[str, Any] = {"metric": key, "metric_label": label, "paper_value": paper}
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in done:
        groups.setdefault(_group_key(r, axes), []).append(r)
    per = []
    for g, rs in sorted(groups.items(), key=lambda kv: _order(kv[0])):
        entry: dict[str, Any] = {**dict(zip(axes, g)), "cases": len(rs),
                                 "stable_fraction": sum(bool(r.get("stable")) for r in rs) / len(rs)}
        gkey = main_metric(spec, dict(zip(axes, g)).get("mode"))[0]  # mode may be an axis: its own metric
        if gkey != key:
            entry["metric"] = gkey
        vals = [_value(r, gkey) for r in rs]
        if spec.monte_carlo_n:
            entry[gkey] = _pcts(vals)
            if spec.experiment == "step":
                for i, name in enumerate(("before", "peak", "after")):
                    entry[f"table2_{name}_mm"] = _pcts([r["table2"][i] for r in rs if r.get("table2")])
            entry["V_p_peak_V"] = _pcts([r.get("V_p_peak_V") for r in rs])
        else:
            entry[gkey] = vals[0] if len(vals) == 1 else _pcts(vals)
            for extra in ("stop_reason", "V_p_peak_V", "spectral_radius", "table2"):
                if extra in rs[0]:
                    entry[extra] = rs[0][extra]
        per.append(entry)
    out["groups"] = per
    if len(axes) == 1 and not spec.monte_carlo_n and paper is not None and spec.experiment == "ramp":
        xs = [e[axes[0]] for e in per]
        if all(isinstance(x, (int, float)) for x in xs):
            order = np.argsort(xs)
            xs_s = [float(xs[i]) for i in order]
            ys = [per[i][key] for i in order]
            out["crossing"] = {"axis": axes[0], "target": paper, "value": _crossing(xs_s, ys, paper),
                               "meaning": f"first {axes[0]} at which {key} reaches the paper's {paper:g}"}
    return out


# ------------------------------------------------------------------------------------------------ figures

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(plt, fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_figures(spec: CampaignSpec, rows: list[dict[str, Any]], summary: dict[str, Any], out: str | Path) -> list[Path]:
    """PNG figures into ``out`` (created); returns their paths."""
    done = [r for r in rows if r.get("status") == "done"]
    if not done:
        return []
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    plt = _plt()
    key, label, paper = main_metric(spec)
    axes = list(spec.grid)
    numeric = [a for a in axes if all(isinstance(r.get(a), (int, float)) for r in done)]
    paths: list[Path] = []
    if spec.monte_carlo_n:
        paths += _histograms(plt, spec, done, axes, out)
    elif len(axes) == 1 and numeric:
        a = axes[0]
        xs = np.array([r[a] for r in done], float)
        ys = np.array([_value(r, key) if _value(r, key) is not None else np.nan for r in done], float)
        o = np.argsort(xs)
        fig, ax = plt.subplots(figsize=(7, 4.2))
        ax.plot(xs[o], ys[o], "o-", label=spec.name)
        stable = np.array([bool(r.get("stable")) for r in done])[o]
        if (~stable).any():
            ax.plot(xs[o][~stable], ys[o][~stable], "rx", ms=9, label="linear check unstable")
        if paper is not None:
            ax.axhline(paper, color="k", ls="--", lw=1, label=f"paper {paper:g}")
        cr = summary.get("crossing", {}).get("value")
        if cr is not None:
            ax.axvline(cr, color="tab:green", ls=":", lw=1.2, label=f"reaches the paper at {cr:.1f}")
        ax.set_xlabel(a)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_title(f"{spec.name}: {key} against {a}")
        paths.append(_save(plt, fig, out / f"{spec.name}_{key}_vs_{a.replace('.', '_')}.png"))
    elif len(axes) == 2 and len(numeric) == 2:
        a, b = axes
        xa, xb = spec.grid[a], spec.grid[b]
        Z = np.full((len(xb), len(xa)), np.nan)
        for r in done:
            v = _value(r, key)
            if v is not None:
                Z[xb.index(r[b]), xa.index(r[a])] = v
        fig, ax = plt.subplots(figsize=(7, 5))
        im = ax.imshow(Z, origin="lower", aspect="auto", cmap="viridis",
                       extent=(-0.5, len(xa) - 0.5, -0.5, len(xb) - 0.5))
        ax.set_xticks(range(len(xa)), [f"{v:g}" for v in xa], rotation=45, fontsize=7)
        ax.set_yticks(range(len(xb)), [f"{v:g}" for v in xb], fontsize=7)
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        fig.colorbar(im, ax=ax, label=label)
        ax.set_title(f"{spec.name}: {key}")
        paths.append(_save(plt, fig, out / f"{spec.name}_{key}_heatmap.png"))
    return paths


def _histograms(plt, spec: CampaignSpec, done: list[dict[str, Any]], axes: list[str], out: Path) -> list[Path]:
    key, label, paper = main_metric(spec)
    metrics = [(key, label, paper)]
    if spec.experiment == "step":
        metrics.append(("table2_after_abs_mm", "|q_1,y| after the step (mm)", None))
    metrics.append(("V_p_peak_V", "largest |stack voltage| (V)", None))
    groups: dict[tuple, list[dict[str, Any]]] = {}
    for r in done:
        groups.setdefault(_group_key(r, axes), []).append(r)
    fig, axs = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 4))
    axs = np.atleast_1d(axs)
    for ax, (k, lab, pap) in zip(axs, metrics):
        for g, rs in sorted(groups.items(), key=lambda kv: _order(kv[0])):
            if k == "table2_after_abs_mm":
                v = [abs(r["table2"][2]) for r in rs if r.get("table2")]
            else:
                v = [x for x in (_value(r, k) for r in rs) if x is not None]
            if not v:
                continue
            name = ", ".join(f"{a}={Path(str(x)).stem if a == 'controller' else x}" for a, x in zip(axes, g)) or "all"
            stable = sum(bool(r.get("stable")) for r in rs) / len(rs)
            n, bins, patches = ax.hist(v, bins=30, alpha=0.55, label=f"{name} ({100 * stable:.0f} % stable)")
            color = patches[0].get_facecolor()
            for p, ls in zip(np.percentile(v, PERCENTILES), (":", "-", ":")):
                ax.axvline(p, color=color, ls=ls, lw=1.2, alpha=1.0)
        if pap is not None:
            ax.axvline(pap, color="k", ls="--", lw=1, label=f"paper {pap:g}")
        ax.set_xlabel(lab)
        ax.set_ylabel("cases")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(f"{spec.name}: {len(done)} Monte-Carlo cases (lines: p5, p50, p95)")
    return [_save(plt, fig, out / f"{spec.name}_histograms.png")]
