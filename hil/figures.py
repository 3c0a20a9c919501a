"""Figures of the HIL runs like the paper's Fig. 8 (ramp) and Fig. 9 (step), PNG via matplotlib Agg."""

from __future__ import annotations

from pathlib import Path

import numpy as np

__all__ = ["write_figures", "MAX_POINTS"]

#: points per curve at most (a ramp run has ~1e6 samples; decimated by striding for plotting only)
MAX_POINTS = 20_000
_STYLE = {"passive": dict(color="0.35", lw=1.0), "active": dict(color="tab:red", lw=1.0)}


def _stride(n: int) -> int:
    return max(1, n // MAX_POINTS)


def write_figures(files: dict[str, Path], out_dir: Path) -> list[Path]:
    """Write Fig. 8a/8b from ``ramp_passive``/``ramp_active`` and Fig. 9a/9b from ``step_*`` recordings.

    ``files`` maps run names (``ramp_passive``, ``ramp_active``, ``step_passive``, ``step_active``) to
    HDF5 files; figures are made for the experiments present. Returns the PNG paths.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hil.recording import read_run

    out_dir = Path(out_dir)
    runs = {name: read_run(p) for name, p in files.items()}
    written: list[Path] = []
    ramp = {m: runs[f"ramp_{m}"] for m in ("passive", "active") if f"ramp_{m}" in runs}
    step = {m: runs[f"step_{m}"] for m in ("passive", "active") if f"step_{m}" in runs}
    if ramp:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, r in ramp.items():
            s = _stride(r.n_rows)
            q = r["q_mm"][::s].astype(float)
            ax.plot(r["F_x_N"][::s], np.hypot(q[:, 0], q[:, 1]), label=m, **_STYLE[m])
        ax.axhline(0.5, color="k", ls=":", lw=0.8)
        ax.set(xlabel="axial load F_x (N)", ylabel="|q| (mm)", title="Fig. 8a: ramp, |q| versus F_x (HIL emulation)")
        ax.legend()
        ax.grid(alpha=0.3)
        written.append(_save(fig, out_dir / "fig8a_q_vs_Fx.png"))
        fig, ax = plt.subplots(figsize=(5, 5))
        for m, r in ramp.items():
            s = _stride(r.n_rows)
            q = r["q_mm"][::s].astype(float)
            ax.plot(q[:, 0], q[:, 1], label=m, **_STYLE[m])
        lim = 0.55
        ax.set(xlim=(-lim, lim), ylim=(-lim, lim), xlabel="q_1,y (mm)", ylabel="q_1,z (mm)", aspect="equal",
               title="Fig. 8b: ramp, q_1,y versus q_1,z")
        ax.axhline(0, color="k", lw=0.5)
        ax.axvline(0, color="k", lw=0.5)
        ax.legend()
        written.append(_save(fig, out_dir / "fig8b_qy_vs_qz.png"))
    if step:
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, r in step.items():
            t, keep = _paper_time(r)
            ax.plot(t[keep], r["F_x_meas_N"][keep], label=f"{m} (load cell)", **_STYLE[m])
        ax.set(xlabel="t (s)", ylabel="F_x (N)", title="Fig. 9a: step load F_x(t)")
        ax.legend()
        ax.grid(alpha=0.3)
        written.append(_save(fig, out_dir / "fig9a_Fx_vs_t.png"))
        fig, ax = plt.subplots(figsize=(6, 4))
        for m, r in step.items():
            t, keep = _paper_time(r)
            ax.plot(t[keep], r["q_mm"][keep, 0], label=m, **_STYLE[m])
        ax.set(xlabel="t (s)", ylabel="q_1,y (mm)", title="Fig. 9b: step, q_1,y(t)")
        ax.legend()
        ax.grid(alpha=0.3)
        written.append(_save(fig, out_dir / "fig9b_qy_vs_t.png"))
    return written


def _paper_time(run):
    """The run's times on the paper's axis (the settle before the step cut off): (t, mask)."""
    from hil.experiments import t_origin_s

    t = run["t_s"] - t_origin_s(run)
    return t, t >= 0.0


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
