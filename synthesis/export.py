"""From a :class:`~synthesis.gainsched.SynthesisResult` to the controller artifact (docs/artifact.md).

Steps: assemble the 2x2 block-diagonal controller from the one-channel result (y and z
are identical and decoupled, eq. 26), rescale its states with one diagonal similarity
for both vertices (numerical hygiene for the runtime; the transfer function and the
affine structure are unchanged), discretise (``synthesis.discretize``), compute the
anti-windup gain and write the artifact through ``rt_core.artifact``, the one module that
owns the format.
"""

from __future__ import annotations

import dataclasses
import json
import math
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from rt_core.artifact import FORMAT_VERSION, ControllerArtifact, schedule_through
from rt_core.kernel import DEFAULT_SCHED_LOWPASS_HZ
from synthesis.discretize import anti_windup_gain, saturated_radius, tustin
from synthesis.gainsched import SynthesisResult
from synthesis.integral import compose, integral_gain
from synthesis.lmi import VertexController
from synthesis.params import DesignParams

__all__ = ["two_channel", "with_integral", "build_artifact", "DEFAULT_ARTIFACT", "QUADRATIC_ARTIFACT", "vertex_matrices"]

#: The shipped default controller (``beamctl synthesize`` on the defaults reproduces it: bounded load
#: rate, FE-fitted design model, piecewise affine in F_x; docs/synthesis.md).
DEFAULT_ARTIFACT = Path(__file__).resolve().parent.parent / "rt_core" / "data" / "controller_default.npz"
#: The paper's formulation, shipped beside the default: arbitrary load rate, one affine controller,
#: on the paper's projection (``beamctl synthesize --params examples/paper_quadratic.toml --load-rate arbitrary``).
QUADRATIC_ARTIFACT = DEFAULT_ARTIFACT.with_name("controller_quadratic.npz")


def _block_diag2(M: NDArray) -> NDArray:
    return scipy.linalg.block_diag(M, M)


def with_integral(result: SynthesisResult, design: DesignParams) -> list[VertexController]:
    """The knot controllers that run, K = F_i K' (``synthesis.integral.compose``), or K' itself without F_i."""
    w_i = integral_gain(design.weights)
    if w_i is None:
        return list(result.controllers)
    return [dataclasses.replace(k, **dict(zip("ABCD", compose(k.A, k.B, k.C, k.D, w_i)))) for k in result.controllers]


def two_channel(result: SynthesisResult, controllers: list[VertexController] | None = None) -> list[VertexController]:
    """The y/z block-diagonal 2x2 controller at every knot (identity for a 2-channel result).

    ``controllers``: the knot controllers to assemble (default ``result.controllers``), e.g. :func:`with_integral`'s.
    """
    ks = list(result.controllers) if controllers is None else controllers
    if result.n_channels == 2:
        return ks
    return [VertexController(A=_block_diag2(k.A), B=_block_diag2(k.B), C=_block_diag2(k.C), D=_block_diag2(k.D),
                             status=k.status, norm_A=k.norm_A, residual=k.residual, seconds=k.seconds,
                             objective=k.objective)
            for k in ks]


def vertex_matrices(ks: list[VertexController]) -> list[tuple[NDArray, NDArray, NDArray, NDArray]]:
    """Plain (A, B, C, D) tuples of vertex controllers."""
    return [(k.A, k.B, k.C, k.D) for k in ks]


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if math.isfinite(obj) else None
    if isinstance(obj, (np.integer,)):
        return int(obj)
    return obj


#: points per segment on which the interpolated saturated dynamics A_d - L_w C_d are checked
AW_CHECK_POINTS = 16
#: a segment is halved at most this often (2^6 = 64 sub-segments) before the export gives up
AW_MAX_HALVINGS = 6


def _aw_radius(d0, d1, L0, L1) -> float:
    """Largest spectral radius of the affinely interpolated A_d - L_w C_d strictly between two knots."""
    return max(saturated_radius((1 - t) * d0[0] + t * d1[0], (1 - t) * d0[2] + t * d1[2], (1 - t) * L0 + t * L1)
               for t in np.linspace(0.0, 1.0, AW_CHECK_POINTS + 1)[1:-1])


def _refine_for_anti_windup(F, ks, disc_k, Lw_k, Ts, f_prewarp_hz):
    """Halve every segment on which the interpolated saturated dynamics are not Schur stable.

    The LQR gain makes ``A_d - L_w C_d`` stable at each knot, not in between: with the integral
    factor's pole at z = 1 the interpolation reached a radius of 1.023 inside 3684-3900 N (measured).
    A new knot at a segment's midpoint carries the continuous controller there (the mean of its
    neighbours: K is affine on the segment, so the continuous schedule is unchanged), Tustin-
    discretised and with its own LQR gain.
    """
    for _ in range(AW_MAX_HALVINGS + 1):
        bad = [i for i in range(len(F) - 1)
               if _aw_radius(disc_k[i], disc_k[i + 1], Lw_k[i], Lw_k[i + 1]) >= 1.0]
        if not bad:
            return F, ks, disc_k, Lw_k
        for i in reversed(bad):
            k_mid = tuple(0.5 * (a + b) for a, b in zip(ks[i], ks[i + 1]))
            d_mid = tustin(*k_mid, Ts, f_prewarp_hz)
            F.insert(i + 1, 0.5 * (F[i] + F[i + 1]))
            ks.insert(i + 1, k_mid)
            disc_k.insert(i + 1, d_mid)
            Lw_k.insert(i + 1, anti_windup_gain(d_mid[0], d_mid[2]))
    raise ValueError(f"anti-windup: the saturated dynamics stay unstable between knots after "
                     f"{AW_MAX_HALVINGS} halvings of segments {bad}")


def build_artifact(result: SynthesisResult, design: DesignParams, *, f_prewarp_hz: float | None = None,
                   extra_meta: dict | None = None) -> tuple[ControllerArtifact, list[tuple[NDArray, ...]]]:
    """The artifact for a synthesis result (two channels, continuous + discrete + anti-windup).

    Every knot controller (the two vertices, or the rate-bounded grid) is Tustin-discretised and
    gets its anti-windup gain; the matrices are then joined affinely between consecutive knots
    (one segment: the affine artifact of the paper; more: a segmented, format-2 artifact).
    Returns the artifact and the discrete knot controllers ``(Ad, Bd, Cd, Dd)``.
    The runtime output limit is ``V_p_limit_V / G_pa`` (V at the real-time output).
    """
    p = design.model
    # Controller states stay in the reconstruction's coordinates (R = S diagonal): the
    # recorded closed-loop Lyapunov matrix below refers to them.
    ks = vertex_matrices(two_channel(result, with_integral(result, design)))
    F = list(result.schedule_knots)
    disc_k = [tustin(*k, p.T_s, f_prewarp_hz) for k in ks]
    Lw_k = [anti_windup_gain(Ad, Cd) for Ad, _, Cd, _ in disc_k]
    F, ks, disc_k, Lw_k = _refine_for_anti_windup(F, ks, disc_k, Lw_k, p.T_s, f_prewarp_hz)
    method = "tustin" if f_prewarp_hz is None else f"tustin, prewarped at {f_prewarp_hz:g} Hz"

    cont = [schedule_through(F, [k[i] for k in ks]) for i in range(4)]
    disc = [schedule_through(F, [d[i] for d in disc_k]) for i in range(4)]
    Lw_e, Lw_g = schedule_through(F, Lw_k)
    try:
        version = metadata.version("beamctl")
    except metadata.PackageNotFoundError:  # running from a source tree
        version = "unknown"
    meta = {
        "format_version": FORMAT_VERSION,
        "beamctl_version": version,
        "u_limit_V": p.V_p_limit_V / p.G_pa,
        "convention": "u = K(F_x) y; y = [y_y, y_z] strain-amplifier voltages in V; u = [u_y, u_z] real-time "
                      "outputs in V before the reconstruction filter and the x G_pa amplifier; F_x in N",
        "discretization": method,
        # the runtime's scheduling low-pass this controller was emulated and verified with (docs/runtime.md)
        "scheduling_lowpass_hz": DEFAULT_SCHED_LOWPASS_HZ,
        "anti_windup": "x+ = Ad x + Bd y + Lw (u_applied - u); Lw = dual discrete LQR gain (Q = I, R = I) at each "
                       "knot (vertex), interpolated affinely between knots",
        "synthesis": _jsonable(result.summary()),
        "params": _jsonable(design.model.to_dict()),
        "weights": _jsonable(design.weights.to_dict()),
        "solver": result.solver,
        "status": result.status,
        "timings_s": _jsonable(result.seconds),
        # Preconditioning data for `beamctl verify` (one channel, design coordinates): the
        # projection of the scaled plant state on the design model and the closed-loop
        # Lyapunov matrix of the synthesis. verify re-checks eq. 51 with it by eigenvalues and
        # uses it only as coordinates for a fresh analysis LMI.
        "design_model": {"W": result.projection["W"].tolist(), "V": result.projection["V"].tolist(),
                         "omega_0": result.projection["omega_0"], "y_scale": result.projection["y_scale"],
                         "X_cl": result.projection["X_cl"].tolist()},
    }
    if "X_cl_1" in result.projection:  # rate-bounded: X_cl affine in the normalised load, gridded BRL
        meta["design_model"].update(X_cl_1=result.projection["X_cl_1"].tolist(),
                                    rate_scaled=float(result.projection["rate_scaled"]),
                                    load_rate_N_per_s=float(result.options.load_rate_N_per_s),
                                    grid=[float(x) for x in result.projection["grid"]])
        if result.projection.get("interval_proof") is not None:  # the synthesis' own proof for every load
            meta["design_model"]["interval_proof"] = dict(result.projection["interval_proof"])
    if extra_meta:
        meta.update(_jsonable(extra_meta))
    json.dumps(meta)  # fail here, not at save time, if something is not JSON
    art = ControllerArtifact(
        A_e=cont[0][0], A_g=cont[0][1], B_e=cont[1][0], B_g=cont[1][1],
        C_e=cont[2][0], C_g=cont[2][1], D_e=cont[3][0], D_g=cont[3][1],
        Ad_e=disc[0][0], Ad_g=disc[0][1], Bd_e=disc[1][0], Bd_g=disc[1][1],
        Cd_e=disc[2][0], Cd_g=disc[2][1], Dd_e=disc[3][0], Dd_g=disc[3][1],
        Ts=float(p.T_s), F_x_min=float(result.F_x_min), F_x_max=float(result.F_x_max), gamma=float(result.gamma),
        meta=meta, Lw_e=Lw_e, Lw_g=Lw_g, F_x_knots=np.array(F) if len(F) > 2 else None)
    return art, disc_k
