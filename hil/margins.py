"""Disk margins of the sampled loop at the plant input, against the truth plant (``beamctl verify``).

The loop that runs: the truth plant of one plane sampled exactly with the emulator's delay (the
model :func:`hil._linear.closed_loop_radius` checks for stability), and the artifact's discrete
controller for the y channel (the channels are decoupled and identical in the shipped artifacts).
Broken at the plant input, the return ratio is ``L(z) = -K_d(z) G(z)`` (the runtime's convention is
u = K y, positive feedback through the plant), ``S = 1/(1 + L)``, ``T = L/(1 + L)``.

The balanced disk margin (skew 0) is ``alpha = 2 / max_w |S - T|`` (Seiler, Packard & Gahinet, "An
introduction to disk margins", IEEE Control Systems 40(5), 2020, eq. 12 with sigma = 0): the loop
stays stable for any simultaneous gain and phase change inside the disk, which contains the gains
``[(2 - alpha)/(2 + alpha), (2 + alpha)/(2 - alpha)]`` and the phases ``+-2 atan(alpha / 2)``. Unlike
the classical margins it does not miss a loop that is "stable by phase, not by gain" (a resonance
with |L| > 1 whose phase happens to be safe): there |S - T| is large whatever the phase.

Not real-time safe (offline analysis).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from hil._linear import closed_loop_radius, sampled_plane
from hil.truth import CONVERGENCE, PlantConfig, TruthModel, build_truth_model, load_plant_config, response_error

__all__ = ["disk_margins", "truth_check", "truth_margins_check", "disk_margin_frequencies", "TRUTH_CHECK_LOADS"]


def disk_margin_frequencies(f_s: float) -> NDArray[np.float64]:
    """Hz: log-spaced below 10 Hz, then 0.25 Hz steps to just below Nyquist (the third mode's
    resonance, zeta ~0.006 at ~900 Hz, is ~11 Hz wide: 40 points across it)."""
    return np.unique(np.concatenate([np.geomspace(1e-3, 10.0, 200), np.arange(10.0, 0.5 * f_s - 0.5, 0.25)]))


def _plant_response(model: TruthModel, F: float, z: NDArray) -> NDArray[np.complex128]:
    """u -> y of one plane of the sampled truth plant at load F (V/V), at the points z of the unit circle."""
    Phi, Gu_early, Gu_late, C, m = sampled_plane(model, [F])
    Phi, Gu_early, Gu_late = Phi[0], Gu_early[0], Gu_late[0]
    lam, V = np.linalg.eig(Phi)
    cv = C @ V
    bl, be = np.linalg.solve(V, Gu_late), np.linalg.solve(V, Gu_early)
    res = (1.0 / (z[:, None] - lam[None, :]))
    # y = C (zI - Phi)^-1 (Gu_late z^-m + Gu_early z^-(m+1)) u
    return (res * cv[None, :]) @ bl * z ** (-m) + (res * cv[None, :]) @ be * z ** (-(m + 1))


#: above this eigenvector condition number the controller's response is computed by solves, not modes
MODAL_COND_MAX = 1e8


def _controller_response(Kd: tuple, z: NDArray) -> NDArray[np.complex128]:
    """The y channel's K_d(z) (V/V): by its modes (fast), or one solve per frequency when those are
    ill-conditioned."""
    Ad, Bd, Cd, Dd = Kd
    h = Ad.shape[0] // 2
    if Ad.shape[0] % 2 == 0 and not (np.any(Ad[:h, h:]) or np.any(Ad[h:, :h]) or np.any(Bd[:h, 1:])
                                      or np.any(Cd[:1, h:])):  # block diagonal: the y block alone
        Ad, Bd, Cd = Ad[:h, :h], Bd[:h], Cd[:, :h]
    n = Ad.shape[0]
    lam, V = np.linalg.eig(Ad)
    if np.linalg.cond(V) < MODAL_COND_MAX:
        cv, vb = Cd[0] @ V, np.linalg.solve(V, Bd[:, 0])
        return (1.0 / (z[:, None] - lam[None, :])) @ (cv * vb) + Dd[0, 0]
    return np.array([(Cd[0] @ np.linalg.solve(zi * np.eye(n) - Ad, Bd[:, 0])) + Dd[0, 0] for zi in z])


def disk_margins(model: TruthModel, art, loads_N, f_hz: NDArray | None = None) -> list[dict[str, Any]]:
    """Balanced disk margin of the sampled loop at the plant input at each load (N), y channel.

    Each entry: ``F_x_N``, ``alpha`` (0 when the nominal loop is unstable), the disk's gain margin
    ``gain_margin_db`` (the upper gain factor in dB) and ``phase_margin_deg``, the frequency where
    |S - T| peaks (``f_hz``), |L| there (``abs_L_at_f``) and the closed loop's spectral radius.
    """
    f = disk_margin_frequencies(model.params.f_s) if f_hz is None else np.asarray(f_hz, float)
    z = np.exp(1j * 2 * np.pi * f / model.params.f_s)
    radii = closed_loop_radius(model, art, list(loads_N))
    out = []
    for F, rad in zip(loads_N, radii):
        Fc = float(min(max(F, art.F_x_min), art.F_x_max))  # the runtime clamps F_x
        L = -_controller_response(art.discrete_at(Fc), z) * _plant_response(model, float(F), z)
        d = np.abs((1.0 - L) / (1.0 + L))  # |S - T|
        k = int(np.argmax(d))
        alpha = 0.0 if rad["radius"] >= 1.0 else float(2.0 / d[k])
        gm = math.inf if alpha >= 2.0 else (20 * math.log10((2 + alpha) / (2 - alpha)) if alpha > 0 else 0.0)
        out.append({"F_x_N": float(F), "alpha": alpha, "gain_margin_db": gm,
                    "phase_margin_deg": math.degrees(2 * math.atan(alpha / 2)), "f_hz": float(f[k]),
                    "abs_L_at_f": float(abs(L[k])), "closed_loop_radius": rad["radius"]})
    return out


#: loads of the truth check: the 5 kHz loop's spectral radius at this many loads over the artifact's range
TRUTH_CHECK_LOADS = 201


def truth_check(art, loads_N, n_loads: int = TRUTH_CHECK_LOADS, config: PlantConfig | None = None) -> dict[str, Any]:
    """The sampled loop against the converged truth plant on ``n_loads`` loads of the artifact's range,
    compared with the full FE (every coupled mode dynamic), and disk margins on ``loads_N``.

    Returns ``{"truth": {...}, disk margin keys..., "passed": bool}``: ``passed`` only when the loop is
    stable at every load (radius < 1) and the truth is converged (:data:`hil.truth.CONVERGENCE`: its
    basis met the response criterion and its radius is within ``radius_abs`` of the full FE's at every
    load). One BLAS thread: these are many small matrices (threads only contend on them).
    """
    from threadpoolctl import threadpool_limits

    config = config or load_plant_config()
    with threadpool_limits(1):
        model = build_truth_model(config)
        full = build_truth_model(dataclasses.replace(config, plant=dataclasses.replace(config.plant,
                                                                                         n_modes=model.n_coupled)))
        loads = np.linspace(art.F_x_min, art.F_x_max, n_loads)
        r_m = closed_loop_radius(model, art, list(loads))
        r_full = closed_loop_radius(full, art, list(loads))
        rad = np.array([r["radius"] for r in r_m])
        diff = np.abs(rad - np.array([r["radius"] for r in r_full]))
        k = int(np.argmax(rad))
        per = disk_margins(model, art, loads_N)
    if model.convergence.get("chosen_by") == "criterion":
        response_ok = model.convergence["response_rel"] <= CONVERGENCE.response_rel
    else:  # a basis fixed by plant.n_modes: measure it
        response_ok = response_error(model, full) <= CONVERGENCE.response_rel
    converged = bool(response_ok and diff.max() <= CONVERGENCE.radius_abs)
    unstable = loads[rad >= 1.0]
    truth = {"n_modes": model.n_modes, "fe_modes": list(model.modes), "static_modes": model.residual.n,
             "chosen_by": model.convergence.get("chosen_by"), "response_rel": model.convergence.get("response_rel"),
             "loads": int(n_loads), "F_x_range_N": [float(loads[0]), float(loads[-1])],
             "radius_max": float(rad[k]), "worst_load_N": float(loads[k]), "worst_f_hz": r_m[k]["frequency_hz"],
             "stable": bool(rad.max() < 1.0),
             "unstable_loads_N": [float(unstable.min()), float(unstable.max())] if len(unstable) else None,
             "full_fe_n_modes": full.n_modes, "full_fe_radius_max": float(max(r["radius"] for r in r_full)),
             "radius_abs_diff_max": float(diff.max()), "converged": converged,
             "criterion": {"response_rel_max": CONVERGENCE.response_rel, "radius_abs_max": CONVERGENCE.radius_abs,
                           "f_max_hz": 0.5 * model.params.f_s},
             "plant": config.source}
    worst = min(per, key=lambda r: r["alpha"])
    return {"truth": truth, "disk_margin_min": worst["alpha"], "disk_margin_min_load_N": worst["F_x_N"],
            "disk_margin_min_f_hz": worst["f_hz"], "disk_gain_margin_min_db": worst["gain_margin_db"],
            "disk_phase_margin_min_deg": worst["phase_margin_deg"], "disk_margins": per,
            "truth_plant": f"{config.source}: the emulator's plant, converged basis ({model.n_modes} dynamic modes), "
                           "y plane, sampled with its delay",
            "passed": bool(truth["stable"] and converged)}


def truth_margins_check(art, design, loads_N) -> dict[str, Any]:
    """``beamctl verify``'s truth-plant section (registered by ``hil.commands``): :func:`truth_check`.

    ``design`` is unused: the truth plant is the emulator's default plant file, not the design model.
    """
    return truth_check(art, loads_N)
