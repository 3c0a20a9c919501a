"""Independent verification of a controller artifact (``beamctl verify``).

Nothing here trusts the LMI solution that produced the artifact: the artifact is read
back through ``rt_core.artifact`` and checked against the **unreduced** weighted plant.

- ``max_frozen_hinf``: H-inf norm of the weighted closed loop (eq. 36) at frozen loads on a
  grid over [F_x_min, F_x_max], computed by python-control (Hamiltonian bisection of
  Bruinsma & Steinbuch, via SLICOT AB13DD when slycot is present) in frequency-scaled
  coordinates (the norm is invariant under s = omega_0 s~).
- ``stable_continuous``: every frozen closed loop has all poles in the open left half plane.
- ``stable_discrete``: the discrete controller against the plant without the Pade model,
  zero-order-hold discretised at Ts, with one sample of computation delay (output computed
  from sample k is applied over [t_k+1, t_k+2)): the 1.5-sample delay the Pade model stood for.
- ``lti_vertex_gamma``: python-control's ``hinfsyn`` at each vertex (lower bounds for any
  controller at that load) and ``conservatism = gamma / max(lti_vertex_gamma)``.
- ``quadratic_certificate``: eq. 51 with one common X for the closed loops at both vertices
  at ``certificate_margin`` x gamma, on the design model (the reduced plant the synthesis
  used): the synthesis' closed-loop Lyapunov matrix re-checked by eigenvalues, and a fresh
  analysis LMI solved in coordinates preconditioned by it. For a rate-bounded artifact
  (``design_model`` records ``X_cl_1`` and the grid) the certificate is the rate-bounded BRL with
  X_cl affine in the load, on the synthesis grid (both signs of the rate): recorded and fresh
  the same way. ``certified`` is the certificate of the artifact's kind.
- ``discretization_mismatch``: largest relative error ||K_d(e^{jwTs}) - K_c(jw)|| / ||K_c(jw)||
  below ``f_max_hz`` on the grid. ``controller_poles_max_hz``: largest |pole| / 2 pi of A_c(F_x).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Any, Callable

import control
import numpy as np
from numpy.typing import NDArray
import scipy.linalg

from rt_core.artifact import CONTINUOUS_NAMES, ControllerArtifact
from rt_core.schedule import PiecewiseAffine
from synthesis.gainsched import balanced_truncation_transform
from synthesis.genplant import Vertex, build_generalized_plant
from synthesis.integral import integral_gain, peel
from synthesis.lmi import (SolverChoice, brl_certificate, brl_rate_certificate, brl_rate_residual, brl_residual,
                           closed_loop)
from synthesis.model.lti import freqresp
from synthesis.model.plant import build_plant
from synthesis.discretize import saturated_radius, tustin
from synthesis.params import DesignParams
from synthesis.weights import W_n, W_r, W_y

__all__ = ["verify_artifact", "split_channels", "hinf_norm", "HINF_RTOL", "figure7", "lti_vertex_gammas", "params_differing",
           "VALUES_BEFORE_KEY"]

#: Relative accuracy asked of the H-inf norm computation.
HINF_RTOL = 1e-6
#: the rate-bounded certificate is also checked on this many points per interval of the synthesis
#: grid (8: eighths, the midpoints among them; 8 (K - 1) + 1 loads for a K-load grid, 49 for 7, 7x)
DENSE_GRID_FACTOR = 8


#: levels (x gamma) tried, in order, by the every-load proof of a rate-bounded artifact; the first proven is
#: ``certificate.level`` (the BRL's level enters only the w and z blocks, so a higher one helps little)
INTERVAL_LEVELS = (1.0, 1.01, 1.02, 1.05, 1.1)


def _interval_certificate(art: ControllerArtifact, gp1, W: NDArray, V: NDArray, w0: float, ys: float,
                          ctrl: PiecewiseAffine, X_cl: NDArray, P1: NDArray, gamma: float, rate: float) -> dict:
    """The rate-bounded BRL for every load of the range (``synthesis.lpv.certificate``): the closed loops
    at the artifact's knots (the controller as the runtime evaluates it: affine between them), P(lam) =
    X_cl + lam P1, in coordinates where P(1/2) = I. The first of :data:`INTERVAL_LEVELS` proven on every
    segment is the level; ``every_load`` false when none is, or the loop is not affine between knots."""
    from synthesis.lpv.certificate import (METHOD, affinity_error, identity_coordinates, interval_margin,
                                          positive_definite)

    F0, F1 = art.F_x_min, art.F_x_max
    coords = identity_coordinates(X_cl + 0.5 * P1)
    if coords is None:
        return {"every_load": False, "method": METHOD, "level": math.nan,
                "interval_error": "the recorded X_cl(1/2) is not positive definite"}
    T, Ti = coords

    def loop_at(lam: float):
        F = F0 + lam * (F1 - F0)
        A, B, C, D = closed_loop(gp1.at(F).scaled(w0, ys).projected(W, V), *_scaled_controller(ctrl.at(F), w0, ys))
        return Ti @ A @ T, Ti @ B, C @ T, D

    knots = (np.asarray(ctrl.knots, dtype=float) - F0) / (F1 - F0)
    affine = affinity_error(loop_at, knots)
    out: dict[str, Any] = {"method": METHOD, "interval_segments": len(knots) - 1, "affinity_error": affine}
    if not affine < 1e-9:
        return {**out, "every_load": False, "level": math.nan,
                "interval_error": f"the closed loop is not affine between knots (deviation {affine:.2g})"}
    loops = [loop_at(float(k)) for k in knots]
    P = [T.T @ (X_cl + float(k) * P1) @ T for k in knots]
    if not positive_definite(P):
        return {**out, "every_load": False, "level": math.nan,
                "interval_error": "the recorded X_cl is not positive definite at every knot"}
    for f in INTERVAL_LEVELS:
        margins = interval_margin(knots, loops, (rate, -rate), P, f * gamma)
        s = int(np.argmin([m for m, _ in margins]))
        if margins[s][0] > 0:
            break
    proven = bool(margins[s][0] > 0)
    return {**out, "every_load": proven, "level": f * gamma if proven else math.nan,
            "interval_min_margin": float(margins[s][0]),
            "interval_worst_load_N": float(F0 + margins[s][1] * (F1 - F0)),
            "interval_level_tried": f * gamma}


def split_channels(art: ControllerArtifact) -> list[PiecewiseAffine] | None:
    """Per-channel continuous controllers if the 2x2 controller is block diagonal (y states first), else None.

    Each a :class:`~rt_core.schedule.PiecewiseAffine` of ``"A", "B", "C", "D"`` on the artifact's knots
    (views of its matrices): ``ch.at(F)`` is ``(A_c, B_c, C_c, D_c)`` of that channel at load F (N).
    """
    n, ny, nu = art.n_states, art.n_y, art.n_u
    if ny != 2 or nu != 2 or n % 2:
        return None
    h = n // 2
    sched = art.schedule
    parts: list[tuple[dict[str, NDArray], dict[str, NDArray]]] = [({}, {}), ({}, {})]
    for name in CONTINUOUS_NAMES:
        rows = (slice(0, h), slice(h, n)) if name in "AB" else (slice(0, 1), slice(1, 2))
        cols = (slice(0, h), slice(h, n)) if name in "AC" else (slice(0, 1), slice(1, 2))
        for i, M in enumerate((sched.e[name], sched.g[name])):
            if np.any(M[..., rows[0], cols[1]]) or np.any(M[..., rows[1], cols[0]]):
                return None
            for c in (0, 1):
                parts[c][i][name] = M[..., rows[c], cols[c]]
    return [PiecewiseAffine(knots=sched.knots, e=e, g=g) for e, g in parts]


def _whole(art: ControllerArtifact) -> PiecewiseAffine:
    """The 2x2 controller's continuous schedule: ``.at(F)`` is ``(A_c, B_c, C_c, D_c)`` at load F (N)."""
    return art.schedule.select(CONTINUOUS_NAMES)


def _continuous_affine(art: ControllerArtifact) -> bool:
    """True when every segment holds the same continuous K_e, K_g: one affine K(F_x) (the export may add
    knots for the discrete schedule and the anti-windup gain alone, ``synthesis.export``)."""
    def same(M: NDArray, s: int) -> bool:  # to round-off: the knots in between are means of their neighbours
        return bool(np.allclose(M[s], M[0], rtol=1e-9, atol=1e-12 * float(np.abs(M).max())))

    sched = art.schedule
    return all(same(M, s) for n in CONTINUOUS_NAMES for M in (sched.e[n], sched.g[n]) for s in range(1, art.n_segments))


def _scaled_controller(K: tuple, omega_0: float, y_scale: float) -> tuple[NDArray, ...]:
    """A physical controller in the synthesis' scaled units (s = omega_0 s~, y~ = y / y_scale)."""
    Ak, Bk, Ck, Dk = K
    r = math.sqrt(omega_0)
    return Ak / omega_0, Bk * y_scale / r, Ck / r, Dk * y_scale


def _peeled(K: PiecewiseAffine, w_i: float) -> PiecewiseAffine:
    """The schedule of K' from that of K = F_i K' (``synthesis.integral.peel`` per segment)."""
    out: dict[str, dict[str, list]] = {part: {n: [] for n in CONTINUOUS_NAMES} for part in "eg"}
    for s in range(K.n_segments):
        for part, mats, w in (("e", K.e, w_i), ("g", K.g, 0.0)):  # K_e + F K_g = F_i K'(F): the load part has no w_i
            for n, M in zip(CONTINUOUS_NAMES, peel(*(mats[n][s] for n in CONTINUOUS_NAMES), w)):
                out[part][n].append(M)
    return PiecewiseAffine(knots=K.knots, e={n: np.stack(v) for n, v in out["e"].items()},
                           g={n: np.stack(v) for n, v in out["g"].items()})


def _scaled_loop(A, B, C, D, omega_0: float):
    r = math.sqrt(omega_0)
    A, B, C = A / omega_0, B / r, C / r
    # diagonal balancing for the eigenvalue problems (similarity: norm unchanged)
    _, (s, _) = scipy.linalg.matrix_balance(A, permute=False, separate=True)
    return A / s[:, None] * s[None, :], B / s[:, None], C * s[None, :], D


def hinf_norm(A: NDArray, B: NDArray, C: NDArray, D: NDArray, omega_0: float = 2 * math.pi * 400) -> float:
    """H-inf norm of a stable continuous system (inf if unstable), computed in scaled coordinates."""
    if np.linalg.eigvals(A).real.max() >= 0:
        return math.inf
    As, Bs, Cs, Ds = _scaled_loop(A, B, C, D, omega_0)
    return float(control.norm(control.ss(As, Bs, Cs, Ds), "inf", tol=HINF_RTOL, print_warning=False))


def _discrete_closed_loop_radius(plant_nopade, Kd: tuple, Ts: float, F: float) -> float:
    """Spectral radius of ZOH plant + one-sample delay + discrete controller at load F."""
    A = plant_nopade.A(F)
    Bu, Cy = plant_nopade.B_u, plant_nopade.C_y
    n, m = A.shape[0], Bu.shape[1]
    # ZOH via the augmented matrix exponential (Van Loan)
    E = scipy.linalg.expm(np.block([[A, Bu], [np.zeros((m, n + m))]]) * Ts)
    Phi, Gam = E[:n, :n], E[:n, n:]
    Ad, Bd, Cd, Dd = Kd
    nk = Ad.shape[0]
    # states [x_p, u_prev, x_K]
    top = np.hstack([Phi, Gam, np.zeros((n, nk))])
    mid = np.hstack([Dd @ Cy, np.zeros((m, m)), Cd])
    bot = np.hstack([Bd @ Cy, np.zeros((nk, m)), Ad])
    return float(np.abs(np.linalg.eigvals(np.vstack([top, mid, bot]))).max())


#: ``max_frozen_hinf_discrete`` may exceed gamma by this fraction: the ZOH loop is not the
#: continuous design problem (the hold's phase, the delay as one whole sample of computation, the
#: Pade model gone), and the issue that asked for it set 5 %.
DISCRETE_HINF_RTOL = 0.05


def discrete_weighted_hinf(design: DesignParams, Kd: tuple, Ts: float, F: float) -> float:
    """H-inf norm of the sampled weighted closed loop of one channel at load F (inf if unstable).

    The plant (``design``'s, built here without the Pade model) is ZOH-discretised at Ts on u and d;
    the controller output computed at sample k is applied over [t_k+1, t_k+2) (one sample of
    computation delay + the hold's half sample: the paper's 1.5 samples). The weights are frequency-
    domain specifications, not hardware, so they are Tustin-discretised (their frequency response
    kept): a ZOH'd W_n would turn its 75x high-frequency gain on a staircase input into a
    differentiator and report norms ~1000x the continuous ones (measured). States
    ``[x_p, u_applied, x_Wn, x_Wy, x_Wr, x_K]``; python-control's norm (SLICOT AB13DD, discrete).
    """
    plant = build_plant(design.model.replace(pade_order=0), n_channels=1)
    w = design.weights
    A = plant.A(F)
    n = A.shape[0]
    M = np.zeros((n + 2, n + 2))
    M[:n, :n], M[:n, n:n + 1], M[:n, n + 1:] = A, plant.B_d * w.W_d, plant.B_u
    E = scipy.linalg.expm(M * Ts)
    Phi, Gd, Gu = E[:n, :n], E[:n, n:n + 1], E[:n, n + 1:]
    Cyt, Cy = plant.C_yt, plant.C_y
    wn, wy, wr = (tustin(s_.A, s_.B, s_.C, s_.D, Ts) if s_ is not None else None for s_ in (W_n(w), W_y(w), W_r(w)))
    Ad, Bd, Cd, Dd = Kd
    sizes = [n, 1, wn[0].shape[0], wy[0].shape[0], 0 if wr is None else wr[0].shape[0], Ad.shape[0]]
    o = np.cumsum([0] + sizes)
    sl = [slice(o[i], o[i + 1]) for i in range(6)]
    p, ua, xn, xy, xr, xk = sl
    N = int(o[-1])
    # y = Cy x_p + n, n = Cn x_n + Dn n_w; u_k = Cd x_K + Dd y_k
    Y = np.zeros((1, N)); Y[:, p] = Cy; Y[:, xn] = wn[2]
    Yw = np.array([[0.0, wn[3][0, 0]]])                       # y's direct part from w = [d_w, n_w]
    A_cl = np.zeros((N, N)); B_cl = np.zeros((N, 2))
    A_cl[p, p], A_cl[p, ua], B_cl[p, 0:1] = Phi, Gu, Gd
    A_cl[ua] = Dd @ Y; A_cl[ua, xk] += Cd; B_cl[ua] = Dd @ Yw
    A_cl[xn, xn], B_cl[xn, 1:2] = wn[0], wn[1]
    A_cl[xy, xy], A_cl[xy, p] = wy[0], wy[1] @ Cyt
    A_cl[xk] = Bd @ Y; A_cl[xk, xk] += Ad; B_cl[xk] = Bd @ Yw
    n_z = 2 if wr is None else 3
    C_cl = np.zeros((n_z, N))
    C_cl[0, xy], C_cl[0, p] = wy[2][0], (wy[3] @ Cyt)[0]     # W_y y_t
    C_cl[1, ua] = w.W_u                                       # W_u u (applied)
    if wr is not None:                                        # W_r u
        A_cl[xr, xr], A_cl[xr, ua] = wr[0], wr[1]
        C_cl[2, xr], C_cl[2, ua] = wr[2][0], wr[3][0, 0]
    if np.abs(np.linalg.eigvals(A_cl)).max() >= 1.0:
        return math.inf
    return float(control.norm(control.ss(A_cl, B_cl, C_cl, np.zeros((n_z, 2)), Ts), "inf", tol=HINF_RTOL,
                              print_warning=False))


def split_discrete_channels(art: ControllerArtifact) -> Callable[[float], list[tuple[NDArray, ...]]]:
    """``F -> [(Ad, Bd, Cd, Dd) of y, of z]`` for a block-diagonal 2x2 artifact (see :func:`split_channels`)."""
    h = art.n_states // 2

    def at(F: float) -> list[tuple[NDArray, ...]]:
        Ad, Bd, Cd, Dd = art.discrete_at(F)
        return [(Ad[:h, :h], Bd[:h, :1], Cd[:1, :h], Dd[:1, :1]), (Ad[h:, h:], Bd[h:, 1:], Cd[1:, h:], Dd[1:, 1:])]
    return at


def _loop_weighted_mismatch(plant_np, delay_s: float, dK: NDArray, Kc: NDArray, f_hz: NDArray, F: float) -> float:
    """Largest sigma_max(dK P (I - K_c P)^-1) over f: the share of the small-gain stability margin of the
    frozen loop (u = K y, y = P u, P with the exact delay ``delay_s``) that the discretisation error dK uses.

    Below 1 the discrete controller cannot destabilise a loop the continuous one stabilises; unlike the
    relative error ||dK|| / ||K_c|| it stays well posed at a zero of K_c (a notch, where |K_c| -> 0).
    """
    w = 2 * np.pi * f_hz
    Cy, Bu = plant_np.C_y, plant_np.B_u
    P = freqresp(plant_np.A(F), Bu, Cy, np.zeros((Cy.shape[0], Bu.shape[1])), w)
    P = P * np.exp(-1j * w * delay_s)[:, None, None]
    loop = P @ np.linalg.inv(np.eye(Bu.shape[1]) - Kc @ P)  # P (I - K_c P)^-1
    return float(np.linalg.norm(dK @ loop, ord=2, axis=(1, 2)).max())


def _controller_freqresp_discrete(Kd: tuple, f_hz: NDArray, Ts: float) -> NDArray:
    Ad, Bd, Cd, Dd = Kd
    z = np.exp(1j * 2 * np.pi * f_hz * Ts)
    n = Ad.shape[0]
    return np.array([Cd @ np.linalg.solve(zi * np.eye(n) - Ad, Bd) + Dd for zi in z])


def _lti_gamma(v: Vertex, omega_0: float, y_scale: float, T: NDArray) -> float:
    s = v.scaled(omega_0, y_scale).transformed(T)
    P = control.ss(s.A, np.hstack([s.B1, s.B2]), np.vstack([s.C1, s.C2]),
                   np.block([[s.D11, s.D12], [s.D21, np.zeros((s.C2.shape[0], s.B2.shape[1]))]]))
    _, _, gam, _ = control.hinfsyn(P, s.C2.shape[0], s.B2.shape[1])
    return float(gam)


@functools.lru_cache(maxsize=8)
def lti_vertex_gammas(design: DesignParams, F_x_min: float, F_x_max: float,
                      omega_0: float = 2 * math.pi * 400.0) -> tuple[float, float]:
    """python-control ``hinfsyn`` gamma of the one-channel weighted plant at both vertices (cached)."""
    gp1 = build_generalized_plant(design, 1, augmented=False)  # bounds for any K, F_i K' included
    y_scale = float(np.abs(gp1.D21).max())
    T, _ = balanced_truncation_transform(gp1.at(F_x_min).scaled(omega_0, y_scale))
    return tuple(_lti_gamma(gp1.at(F), omega_0, y_scale, T) for F in (F_x_min, F_x_max))


def _preconditioned(loops: list[tuple], P: NDArray) -> list[tuple] | None:
    """The closed loops in coordinates where the Lyapunov matrix P is I (None if P is not positive definite)."""
    from synthesis.lpv.certificate import identity_coordinates

    coords = identity_coordinates(P)
    if coords is None:
        return None
    T, Ti = coords
    return [(Ti @ A @ T, Ti @ B, C @ T, D) for A, B, C, D in loops]


#: What an artifact that predates a parameter key was synthesised with: the behaviour of the code
#: before the key was added (design_model_fit arrived with the default 0, the paper's projection,
#: and became 1 later). Model keys only; ``weights.*`` keys have kept their defaults so far.
VALUES_BEFORE_KEY: dict[str, float | int] = {"design_model_fit": 0, "weights.I_fc_hz": 0.0}


def params_differing(art: ControllerArtifact, design: DesignParams) -> list[str]:
    """Keys whose value in the artifact's recorded parameters differs from ``design`` (missing counts).

    A key the artifact does not record because it predates that parameter counts with the value
    the code had before the key existed (:data:`VALUES_BEFORE_KEY`), or, for a key not listed
    there, is not counted when ``design`` has the parameter's default.
    """
    def flat(d: DesignParams) -> dict:
        return {**d.model.to_dict(), **{f"weights.{k}": v for k, v in d.weights.to_dict().items()}}

    params = art.meta.get("params", {})
    weights = {f"weights.{k}": v for k, v in art.meta.get("weights", {}).items()}
    recorded = {**{k: v for k, v in VALUES_BEFORE_KEY.items() if k not in params and k not in weights},
                **params, **weights}
    now, default = flat(design), flat(DesignParams())
    return sorted(k for k in set(recorded) | set(now) if recorded.get(k) != now.get(k)
                  and not (k not in recorded and k in default and now.get(k) == default[k]))


def verify_artifact(art: ControllerArtifact, design: DesignParams, *, n_loads: int = 60, f_max_hz: float = 500.0,
                    certificate_margin: float = 1.01, solver: str = "clarabel",
                    omega_0: float = 2 * math.pi * 400.0, analysis_lmi: bool = True,
                    progress: Callable[[str, float], None] | None = None) -> dict[str, Any]:
    """Run every check of the module docstring; returns a JSON-ready dict with ``passed``.

    ``analysis_lmi=False`` skips the fresh analysis LMI of the certificate (for the shipped
    rate-bounded artifact, 7 loads, 173 of the 184 s); the recorded Lyapunov
    matrix is still re-checked by eigenvalues, and ``certified`` then rests on that alone.
    """
    if n_loads < 2:
        raise ValueError(f"n_loads must be >= 2, got {n_loads}")
    say = progress or (lambda msg, frac: None)
    t_all = time.perf_counter()
    loads = np.linspace(art.F_x_min, art.F_x_max, n_loads)
    channels = split_channels(art)
    n_ch = 1 if channels is not None else 2
    # K = F_i K' (synthesis.integral) is checked as one controller against the plant without F_i
    gp = build_generalized_plant(design, n_ch, augmented=False)
    ctrl = channels[0] if channels is not None else _whole(art)
    identical = channels is not None and channels[0] == channels[1]
    out: dict[str, Any] = {"gamma": art.gamma, "n_loads": n_loads, "F_x_range_N": [art.F_x_min, art.F_x_max],
                           "checked_as": ("one channel (2x2 controller is block diagonal with identical channels)"
                                          if identical else "per channel" if channels else "full 2x2"),
                           "controller_states": art.n_states,
                           # the checks use ``design``; an artifact synthesised with other parameters is
                           # checked against a different model (e.g. an older default), so say so
                           "params_differing_from_artifact": params_differing(art, design)}
    # --- frozen H-inf and continuous stability on the grid ---
    t0 = time.perf_counter()
    ctrl_list = channels if (channels is not None and not identical) else [ctrl]
    norms, max_re = [], []
    for i, F in enumerate(loads):
        worst_norm, worst_re = 0.0, -math.inf
        for c in ctrl_list:
            A, B, C, D = closed_loop(gp.at(F), *c.at(F))
            worst_re = max(worst_re, float(np.linalg.eigvals(A).real.max()))
            worst_norm = max(worst_norm, hinf_norm(A, B, C, D, omega_0))
        norms.append(worst_norm)
        max_re.append(worst_re)
        if i % 10 == 0:
            say(f"frozen H-inf norms: {i + 1}/{n_loads}", 0.05 + 0.45 * i / n_loads)
    out["frozen_hinf"] = [{"load_N": float(F), "hinf": float(h)} for F, h in zip(loads, norms)]
    out["max_frozen_hinf"] = float(max(norms))
    out["stable_continuous"] = bool(max(max_re) < 0)
    out["closed_loop_max_real_part_rad_s"] = float(max(max_re))
    out["seconds_frozen"] = time.perf_counter() - t0

    # --- discrete closed loop with the true sampling delay ---
    t0 = time.perf_counter()
    plant_np = build_plant(design.model.replace(pade_order=0), n_channels=2)
    radii = [_discrete_closed_loop_radius(plant_np, art.discrete_at(F), art.Ts, F) for F in loads]
    out["stable_discrete"] = bool(max(radii) < 1.0)
    out["discrete_spectral_radius_max"] = float(max(radii))
    # the weighted closed loop that runs: ZOH generalised plant (no Pade, the delay as one sample of
    # computation) with the discrete controller; per channel like the frozen continuous norms
    # (a coupled 2x2 controller has no one-channel weighted loop: not checked, so not certified)
    dnorms = []
    if channels is not None:
        dchannels = split_discrete_channels(art)
        for i, F in enumerate(loads):
            Kds = dchannels(F)
            dnorms.append(max(discrete_weighted_hinf(design, Kd, art.Ts, F) for Kd in (Kds[:1] if identical else Kds)))
            if i % 10 == 0:
                say(f"discrete H-inf norms: {i + 1}/{n_loads}", 0.5 + 0.1 * i / n_loads)
    out["frozen_hinf_discrete"] = [{"load_N": float(F), "hinf": float(h)} for F, h in zip(loads, dnorms)]
    out["max_frozen_hinf_discrete"] = float(max(dnorms)) if dnorms else math.nan
    out["discrete_hinf_rtol"] = DISCRETE_HINF_RTOL
    # --- discretisation mismatch and controller poles ---
    f = np.geomspace(1.0, f_max_hz, 200)
    mismatch = 0.0
    mismatch_loop = 0.0
    poles_hz = 0.0
    ctrl_unstable = -math.inf
    for F in loads:
        Kc = art.continuous_at(F)
        Hc = freqresp(*Kc, 2 * np.pi * f)
        Hd = _controller_freqresp_discrete(art.discrete_at(F), f, art.Ts)
        num = np.linalg.norm(Hd - Hc, ord=2, axis=(1, 2))
        den = np.linalg.norm(Hc, ord=2, axis=(1, 2))
        mismatch = max(mismatch, float((num / den).max()))
        mismatch_loop = max(mismatch_loop, _loop_weighted_mismatch(plant_np, design.model.delay_samples * art.Ts,
                                                                    Hd - Hc, Hc, f, F))
        ev = np.linalg.eigvals(Kc[0])
        poles_hz = max(poles_hz, float(np.abs(ev).max() / (2 * np.pi)))
        ctrl_unstable = max(ctrl_unstable, float(ev.real.max()))
    out["discretization_mismatch"] = mismatch
    out["discretization_mismatch_loop"] = mismatch_loop
    out["discretization_f_max_hz"] = f_max_hz
    out["controller_poles_max_hz"] = poles_hz
    out["controller_max_real_part_rad_s"] = ctrl_unstable
    if art.Lw_e is not None:
        rho = 0.0
        for F in loads:
            Ad, _, Cd, _ = art.discrete_at(F)
            rho = max(rho, saturated_radius(Ad, Cd, art.anti_windup_at(F)))
        out["anti_windup_spectral_radius_max"] = rho
    out["seconds_discrete"] = time.perf_counter() - t0
    say("discrete checks done", 0.6)

    # --- LTI lower bounds at the vertices ---
    t0 = time.perf_counter()
    lti = list(lti_vertex_gammas(design, art.F_x_min, art.F_x_max, omega_0))
    out["lti_vertex_gamma"] = lti
    out["conservatism"] = float(art.gamma / max(lti))
    out["seconds_lti"] = time.perf_counter() - t0
    say("LTI vertex bounds done", 0.75)

    # --- quadratic certificate (eq. 51) at the vertices with one common X ---
    # On the design model (the reduced plant the synthesis used, rebuilt from the artifact's
    # recorded projection): that is the model the LMI's gamma is a statement about; the
    # truncated states are covered by the frozen checks above on the unreduced plant.
    # Two ways, both reported: (a) the closed-loop Lyapunov matrix recorded by the synthesis,
    # re-checked here by eigenvalues of eq. 51 at the closed loops built from the artifact's
    # own matrices; (b) a fresh analysis LMI (cvxpy) in coordinates where that matrix is I.
    t0 = time.perf_counter()
    g_cert = certificate_margin * art.gamma
    cert: dict[str, Any] = {"gamma": g_cert}
    dm = art.meta.get("design_model")
    certified = False
    rate_bounded = dm is not None and "X_cl_1" in dm
    cert["kind"] = "rate-bounded (gridded)" if rate_bounded else "quadratic"
    if not out["stable_continuous"]:
        cert["error"] = "skipped: a frozen closed loop is unstable, no quadratic certificate can exist"
    elif dm is not None and art.n_segments > 1 and not rate_bounded and not _continuous_affine(art):
        # a piecewise-affine closed loop is not affine in F_x: the two-vertex argument does not hold
        cert["error"] = "segmented artifact without a rate-bounded record (X_cl_1, grid): no certificate attempted"
    elif dm is not None:
        # the record is for one channel when the synthesis solved one (identical channels),
        # else for the full 2x2 problem; the controller checked must match it
        W, V, X_cl = (np.asarray(dm[k], dtype=float) for k in ("W", "V", "X_cl"))
        w0, ys = float(dm["omega_0"]), float(dm["y_scale"])
        one = identical and W.shape[1] == build_generalized_plant(design, 1).order
        gp1 = build_generalized_plant(design, 1 if one else 2)  # augmented with F_i, as synthesised
        ctrl_c = ctrl if one else _whole(art)
        w_i = integral_gain(design.weights)
        if w_i is not None:  # the record is for K' on the plant with F_i: peel F_i off the artifact's K
            ctrl_c = _peeled(ctrl_c, w_i)
        # quadratic: the two vertices; rate-bounded: the synthesis grid (normalised loads)
        lams = np.asarray(dm["grid"], dtype=float) if rate_bounded else np.array([0.0, 1.0])
        loads_N = [art.F_x_min + float(lam) * (art.F_x_max - art.F_x_min) for lam in lams]
        loops = []
        for F in loads_N:
            vd = gp1.at(F).scaled(w0, ys).projected(W, V)
            loops.append(closed_loop(vd, *_scaled_controller(ctrl_c.at(F), w0, ys)))
        if X_cl.shape != loops[0][0].shape:
            cert["error"] = f"recorded X_cl has shape {X_cl.shape}, closed loop has {loops[0][0].shape}"
        else:
            if rate_bounded:
                # X_cl(lam) = X_cl + lam (X_cl_1 - X_cl), dX_cl/dt = +-rate (X_cl_1 - X_cl), on the grid
                rate = float(dm["rate_scaled"])
                P1 = np.asarray(dm["X_cl_1"], dtype=float) - X_cl
                res_rec = brl_rate_residual(loops, lams, X_cl, P1, g_cert, rate)
                cert.update(load_rate_N_per_s=dm.get("load_rate_N_per_s"), grid_N=loads_N)
                # and between the grid loads, where the schedule is used too: DENSE_GRID_FACTOR x as many
                # loads, the grid's midpoints and quarter points among them
                dense = np.linspace(0.0, 1.0, DENSE_GRID_FACTOR * (len(lams) - 1) + 1)
                dense_loops = [closed_loop(gp1.at(art.F_x_min + float(lam) * (art.F_x_max - art.F_x_min))
                                           .scaled(w0, ys).projected(W, V),
                                           *_scaled_controller(ctrl_c.at(art.F_x_min + float(lam)
                                                                         * (art.F_x_max - art.F_x_min)), w0, ys))
                               for lam in dense]
                res_dense = [brl_rate_residual([lp], [lam], X_cl, P1, g_cert, rate)
                             for lp, lam in zip(dense_loops, dense)]
                k = int(np.argmax(res_dense))
                cert.update(dense_grid_points=len(dense), dense_grid_residual=float(res_dense[k]),
                            dense_grid_worst_load_N=float(art.F_x_min + dense[k] * (art.F_x_max - art.F_x_min)))
                # every load: the recorded X_cl(lam), affine, and the controller as the runtime evaluates it
                # (affine between the artifact's knots), proven on every segment (synthesis.lpv.certificate)
                cert.update(_interval_certificate(art, gp1, W, V, w0, ys, ctrl_c, X_cl, P1, art.gamma, rate))
                centre = X_cl + 0.5 * P1  # X_cl(1/2): the fresh LMI runs where it is I
                fresh = functools.partial(brl_rate_certificate, grid=lams, gamma=g_cert, rate=rate)
            else:
                res_rec = brl_residual(loops, X_cl, g_cert)
                centre = X_cl
                fresh = functools.partial(brl_certificate, gamma=g_cert)
            cert["recorded_X_residual"] = res_rec
            ok = False
            if not analysis_lmi:
                cert["analysis_lmi_status"] = "skipped"
            elif (pre := _preconditioned(loops, centre)) is not None:
                # the rate-bounded LMI (1190 variables, 14 PSD blocks of 39 x 39 for the default controller) took
                # Clarabel 102-114 s in 11 iterations (its KKT system holds every block dense) and SCS 14 s to a
                # solution that checks (residual -1.4e-6, measured): SCS first, Clarabel when SCS's does not check.
                # Either way the certificate is the numpy eigenvalue check of the returned P.
                order = ["scs", solver] if rate_bounded and solver == "clarabel" else [solver]
                for name in order:
                    ok, status, res, _ = fresh(pre, solver=SolverChoice(name))
                    if ok:
                        break
                cert.update(analysis_lmi_status=status, analysis_lmi_residual=res, analysis_lmi_certified=ok,
                            analysis_lmi_solver=name)
            certified = bool(res_rec < 0 or ok)
            if not rate_bounded:
                # one P, closed loop affine in F_x over the whole range (one segment): the BRL is affine in
                # F_x, so its two vertices prove it for every load (the paper's argument, eq. 51)
                cert.update(every_load=bool(certified),
                            method="one P, closed loop affine in F_x: the BRL at the two vertices (convexity)",
                            level=g_cert if certified else math.nan)
        cert["model"] = (f"design model: {W.shape[0]} of {W.shape[1]} states "
                         f"({'one channel' if one else 'both channels, 2x2'})")
    else:
        cert["error"] = "artifact has no design_model record: no certificate attempted"
    # ``certified``: the certificate of the artifact's kind (quadratic, or gridded rate-bounded);
    # ``quadratic_certificate`` is the same value for a quadratic artifact, None otherwise
    out["certified"] = certified
    out["quadratic_certificate"] = certified if cert.get("kind", "quadratic") == "quadratic" else None
    out["certificate"] = cert
    out["seconds_certificate"] = time.perf_counter() - t0
    out["seconds"] = time.perf_counter() - t_all
    # NaN (a coupled 2x2 controller, not checked) compares False: not certified
    out["discrete_certified"] = bool(out["max_frozen_hinf_discrete"] <= art.gamma * (1 + DISCRETE_HINF_RTOL))
    cert.setdefault("every_load", False)
    cert.setdefault("method", "none")
    cert.setdefault("level", math.nan)
    # a certificate on the grid alone does not pass: the controller runs between the grid loads too
    out["passed"] = bool(out["max_frozen_hinf"] <= art.gamma * (1 + 1e-3) and out["stable_continuous"]
                         and out["stable_discrete"] and out["discrete_certified"] and out["certified"]
                         and cert["every_load"] and cert["level"] <= INTERVAL_LEVELS[-1] * art.gamma)
    say("verification done", 1.0)
    return out


def figure7(art: ControllerArtifact, design: DesignParams, path, loads_N=None) -> None:
    """Paper Fig. 7: |d -> y_t| open and closed loop at the given loads, with the eq. 52 bound times gamma.

    Default loads: the paper's 337 and 3000 N and the artifact's upper vertex (the paper's 5000 N
    lies outside the default design range; the controller is not defined there).
    """
    loads_N = (337.0, 3000.0, art.F_x_max) if loads_N is None else loads_N
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from synthesis.weights import W_y

    plant = build_plant(design.model, n_channels=1)
    ch = split_channels(art)
    ctrl = ch[0] if ch is not None else None
    f = np.geomspace(1.0, 2000.0, 800)
    w = 2 * np.pi * f
    fig, ax = plt.subplots(figsize=(7, 4.5))
    styles = ["-", "--", ":"]
    for F, ls in zip(loads_N, styles):
        H_ol = freqresp(plant.A(F), plant.B_d, plant.C_y, np.zeros((1, 1)), w)[:, 0, 0]
        ax.loglog(f, np.abs(H_ol), ls, color="0.45", label=f"open loop, {F:.0f} N")
        if ctrl is not None:
            Ak, Bk, Ck, Dk = ctrl.at(F)
            A = np.block([[plant.A(F) + plant.B_u @ Dk @ plant.C_y, plant.B_u @ Ck], [Bk @ plant.C_y, Ak]])
            B = np.vstack([plant.B_d, np.zeros((Ak.shape[0], 1))])
            C = np.hstack([plant.C_y, np.zeros((1, Ak.shape[0]))])
            H_cl = freqresp(A, B, C, np.zeros((1, 1)), w)[:, 0, 0]
            ax.loglog(f, np.abs(H_cl), ls, color="C0", label=f"closed loop, {F:.0f} N")
    wy = W_y(design.weights)
    Wy = freqresp(wy.A, wy.B, wy.C, wy.D, w)[:, 0, 0]
    bound = art.gamma / np.abs(design.weights.W_d * Wy)
    ax.loglog(f, bound, color="C3", label=r"$\gamma\,\Gamma_{d\to y_t}$ (eq. 52 times $\gamma$)")
    ax.set_xlabel("frequency in Hz")
    ax.set_ylabel(r"$|P_{d\to y_t}|$ in V/(N mm)")
    ax.set_title("Disturbance to measured output, open and closed loop (cf. paper Fig. 7)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
