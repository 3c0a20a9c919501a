"""One campaign case, as a Dask worker runs it: plant and controller from the case, a co-simulation, metrics.

:func:`run_case` takes plain data (the case dict from :meth:`hil.campaign.spec.CampaignSpec.cases` and
the campaign's assets: controller artifacts as bytes, the base plant file as text) so that it runs on
any worker, local or remote, without the client's files. It never raises for a failure of the case
itself: the row then has ``status = "failed"`` and the error.

Metrics (docs/campaigns.md): the run summaries' (``F_x_p_N`` / ``F_x_a_N`` and ``stop_reason`` for
ramps, ``table2`` [before, peak, after] mm for steps), ``V_p_peak_V`` (largest |stack voltage|),
``t_at_limit_s`` (time with a stack at its limit), ``q_max_mm``, ``misses`` (0 in a co-simulation),
and the linear closed-loop spectral radius against the case's own truth plant at the loads the run
visited (``spectral_radius``, at ``spectral_radius_F_x_N``). ``stable``: that radius is below 1 and
|q| stayed within the rig's admissible 0.5 mm where the experiment has no stop condition (steps).
"""

from __future__ import annotations

import dataclasses
import math
import os
import tempfile
import time
import tomllib
import traceback
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_case", "plant_config_for", "SHIPPED"]

#: the shipped artifacts by their campaign names
SHIPPED = {"default": "controller_default.npz", "quadratic": "controller_quadratic.npz"}

_ARTIFACT_FILES: dict[str, str] = {}  # sha256 -> a file of this worker process holding the artifact


def shipped_path(name: str) -> Path:
    import rt_core

    return Path(rt_core.__file__).with_name("data") / SHIPPED[name]


def _artifact_file(data: bytes, suffix: str = ".npz") -> str:
    """Bytes as a file of this process (ControllerArtifact.load and the CSV profile read a path), cached by content."""
    import hashlib

    key = hashlib.sha256(data).hexdigest() + suffix
    path = _ARTIFACT_FILES.get(key)
    if path is None or not os.path.exists(path):
        fd, path = tempfile.mkstemp(prefix="beamctl-campaign-", suffix=suffix)
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        _ARTIFACT_FILES[key] = path
    return path


def _text_file(text: str, suffix: str) -> str:
    return _artifact_file(text.encode("utf-8"), suffix)


def plant_config_for(params: dict[str, Any], plant_text: str | None, seed: int | None, source: str = "campaign"):
    """The case's :class:`hil.truth.PlantConfig`: the base plant file with the case's ``plant.*`` values
    (and ``stack_limit_V`` as ``plant.V_p_limit_V``), the noise seed when the case has its own.

    Returns ``(config, u_limit_V or None)``.
    """
    from hil.campaign.spec import plant_keys
    from hil.truth import PlantConfig

    cfg = PlantConfig.from_dict(tomllib.loads(plant_text) if plant_text else {}, source=source)
    keys = plant_keys()
    model_changes: dict[str, Any] = {}
    plant_changes: dict[str, Any] = {}
    u_limit = params.get("u_limit_V")
    for name, v in params.items():
        if name.startswith("plant."):
            meta = keys[name]
            (model_changes if meta["table"] == "model" else plant_changes)[meta["key"]] = v
    if "stack_limit_V" in params:
        plant_changes["V_p_limit_V"] = float(params["stack_limit_V"])
    if seed is not None:
        plant_changes["seed"] = int(seed)
    model = cfg.model.replace(**model_changes) if model_changes else cfg.model
    plant = dataclasses.replace(cfg.plant, **plant_changes) if plant_changes else cfg.plant
    cfg = PlantConfig(model=model, plant=plant, source=source)
    if "stack_limit_V" in params:
        u_limit = float(params["stack_limit_V"]) / cfg.model.G_pa  # the same limit before the amplifier
    return cfg, (None if u_limit is None else float(u_limit))


def _profile(base: dict[str, Any], profile_text: str | None) -> tuple[str, str | None]:
    exp = base["experiment"]
    if exp in ("ramp", "step"):
        return exp, None
    if exp == "constant":
        return "profile", f"constant:{base['F_x_N']}"
    # a CSV profile: the client's file as text, written here (a remote worker has not got the file)
    return "profile", _text_file(profile_text or Path(exp).read_text(encoding="utf-8"), ".csv")


def _check_loads(run, experiment: str) -> list[float]:
    """Loads of the linear check: those of hil.experiments.LINEAR_CHECK_LOADS_N the run reached, and its
    largest load (a step's peak, a ramp's stop)."""
    from hil.experiments import LINEAR_CHECK_LOADS_N

    F = run["F_x_N"]
    lo, hi = float(np.min(F)), float(np.max(F))
    loads = [L for L in LINEAR_CHECK_LOADS_N if lo - 1.0 <= L <= hi + 1.0]
    return sorted(set(loads + [round(hi, 1)] + ([round(lo, 1)] if experiment != "ramp" else [])))


def run_case(case: dict[str, Any], assets: dict[str, Any], out_dir: str | None = None) -> dict[str, Any]:
    """Run one case; returns its row (parameters, seed, metrics, status, wall time). Never raises for the case."""
    t0 = time.monotonic()
    row: dict[str, Any] = {"id": case["id"], "index": case["index"], **case["params"],
                           "seed": case["seed"], "status": "failed"}
    for name, f in case.get("mc_factors", {}).items():
        row[f"{name}:factor"] = f
    try:
        row.update(_run(case, assets, out_dir))
        row["status"] = "done"
    except Exception as exc:  # noqa: BLE001 - a failed case is recorded, the campaign goes on
        row["error"] = f"{type(exc).__name__}: {exc}"
        row["traceback"] = traceback.format_exc(limit=8)
    row["wall_s"] = time.monotonic() - t0
    row["worker_pid"] = os.getpid()
    return row


def _run(case: dict[str, Any], assets: dict[str, Any], out_dir: str | None) -> dict[str, Any]:
    from hil._linear import closed_loop_radius
    from hil.experiments import Q_STOP_MM, RunSpec, ramp_metrics, run_one, step_metrics
    from hil.recording import read_run
    from hil.truth import build_truth_model
    from rt_core.artifact import ControllerArtifact

    base, params = case["base"], case["params"]
    mode = params.get("mode", base["mode"])
    ctrl_name = params.get("controller", base["controller"])
    cfg, u_limit = plant_config_for(params, assets.get("plant_text"), case["seed"])
    experiment, profile = _profile(base, assets.get("profile_text"))
    art_path = _artifact_file(assets["controllers"][ctrl_name]) if mode == "active" else None
    record = out_dir is not None
    out = Path(out_dir) / case["id"] if record else Path(tempfile.gettempdir())
    spec = RunSpec(experiment=experiment, mode=mode, out=out, transport="cosim",
                   controller=Path(art_path) if art_path else None, seed=None, duration_s=base.get("duration_s"),
                   u_limit_V=u_limit, record=record, profile=profile, linear_check=False)
    o = run_one(spec, config=cfg)
    run = read_run(o.path) if record else o.run_data
    res: dict[str, Any] = {"rows": run.n_rows, "sim_s": run.n_rows / cfg.model.f_s,
                           "realtime_factor": o.emulator.get("realtime_factor"),
                           "stop_reason": o.emulator.get("reason"), "misses": int(o.loop.get("misses") or 0),
                           "M_0_Nmm": run.attrs["calibration"]["M_0_Nmm"], "e_mm": run.attrs["calibration"]["e_mm"],
                           "effective_delay_samples": run.attrs["effective_delay_samples"],
                           "noise_seed": cfg.plant.seed,
                           "u_limit_applied_V": u_limit if u_limit is not None else run.attrs.get("u_limit_V"),
                           "V_p_limit_applied_V": cfg.plant.V_p_limit_V}
    if record:
        res["recording"] = str(o.path)
    Vp = np.abs(run["V_p_V"]).max() if run.n_rows else 0.0
    res["V_p_peak_V"] = float(Vp)
    res["t_at_limit_s"] = float(np.count_nonzero(run["flags"] & 3) / cfg.model.f_s)
    q = run["q_mm"].astype(float)
    res["q_max_mm"] = float(np.max(np.hypot(q[:, 0], q[:, 1]))) if run.n_rows else 0.0
    if experiment == "ramp":
        m = ramp_metrics(run)
        res["F_x_a_N" if mode == "active" else "F_x_p_N"] = m["F_x_stop_N"]
        res["stop_reason"] = m["stop_reason"]
        res["direction_deg"] = m.get("direction_deg")
    elif experiment == "step":
        m = step_metrics(run)
        res["table2"] = m["table2"]
        res["t_peak_s"] = m.get("t_peak_s")
    art = ControllerArtifact.load(art_path) if art_path else None
    if art is None:
        from hil.experiments import passive_artifact

        art = passive_artifact()
    loads = _check_loads(run, experiment)
    lc = closed_loop_radius(build_truth_model(cfg), art, loads)
    worst = max(lc, key=lambda r: r["radius"])
    res["spectral_radius"] = worst["radius"]
    res["spectral_radius_F_x_N"] = worst["F_x_N"]
    res["spectral_radius_hz"] = worst["frequency_hz"]
    bounded = experiment != "step" or res["q_max_mm"] <= Q_STOP_MM
    res["stable"] = bool(worst["radius"] < 1.0 and bounded and math.isfinite(res["q_max_mm"]))
    return res
