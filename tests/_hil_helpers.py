"""Helpers for the hil tests: an independent reference integration of the truth plant (scipy solve_ivp)."""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp

from hil.emulator import Emulator, plane_system


def reference_run(emu: Emulator, u_seq: np.ndarray, rtol: float = 1e-11, atol: float = 1e-13,
                  delay_shift_s: float | None = None):
    """Integrate the continuous truth plant sample by sample with DOP853.

    ``delay_shift_s`` None: u_seq[k] held over [t_k, t_k+1). A number s: u_seq[k] acts over
    [t_k + s, t_k+1 + s) (0 before t_0 + s), the delay line of the emulator written out directly.

    Independent of the emulator's discretisation: F_x(t) is the profile evaluated at every time the
    solver asks (not linear within a sample), the plant's matrices (with the static response of the
    modes not integrated) evaluated at that load, d(t) = (M_0 + e F_x(t)) direction, and the stack
    voltage is limited inside the right-hand side. Returns y (n, 2) V and q_true (n, 2) mm at t_k.
    """
    m, cal = emu.model, emu.calibration
    T = 1.0 / m.params.f_s
    cache: dict[float, tuple] = {}

    def at(F: float) -> tuple:  # (A, B_d, b_u, r_u) at load F (N), the last few loads kept
        if F not in cache:
            if len(cache) > 64:
                cache.clear()
            A, _, Bd = plane_system(m, F)
            b = m.beam_at(F)
            cache[F] = (A, Bd, b.b_u[0], float(b.r_u[0]), b.c_mid[0], float(b.q_u[0]), float(b.q_d[0]))
        return cache[F]

    nrf, n = m.rf.n, m.n_modes
    v = slice(nrf + n, nrf + 2 * n)
    G_pa, lim = m.params.G_pa, m.plant.V_p_limit_V
    Crf, Drf = m.rf.C[0], float(m.rf.D[0, 0])
    sg_b = m.sg.B[:, 0]
    th = math.radians(cal.direction_deg)
    Z = emu.initial_state()
    y = np.zeros((len(u_seq), 2))
    q = np.zeros((len(u_seq), 2))
    for p, dirp in enumerate((math.cos(th), math.sin(th))):
        z = Z[p].copy()

        def rhs(t, z, u):
            F = float(emu.profile.evaluate(t))
            d = cal.moment_Nmm(F) * dirp
            Vp_lin = G_pa * (Crf @ z[:nrf] + Drf * u)
            Vp = min(max(Vp_lin, -lim), lim)
            A, Bd, b_u, r_u = at(F)[:4]
            dz = A @ z + Bd * d
            dz[:nrf] += m.rf.B[:, 0] * u
            # the linear system has V_p = G_pa (...) built in: replace it by the limited value
            dz[v] += b_u * (Vp - Vp_lin) + b_u * G_pa * Drf * u
            dz[nrf + 2 * n:] += sg_b * r_u * (Vp - Vp_lin) + sg_b * r_u * G_pa * Drf * u
            return dz

        for k, u in enumerate(u_seq[:, p]):
            F_k = float(emu.profile.evaluate(k * T))
            c_mid, q_u, q_d = at(F_k)[4:]
            y[k, p] = m.sg.C[0] @ z[nrf + 2 * n:]
            i_now = k if delay_shift_s is None else int(math.floor(k - delay_shift_s / T + 1e-9))  # acting at t_k
            u_now = float(u_seq[i_now, p]) if i_now >= 0 else 0.0
            Vp_k = min(max(G_pa * (Crf @ z[:nrf] + Drf * u_now), -lim), lim)
            q[k, p] = c_mid @ z[nrf:nrf + n] + q_u * Vp_k + q_d * cal.moment_Nmm(F_k) * dirp
            if delay_shift_s is None:
                pieces = [(k * T, (k + 1) * T, float(u))]
            else:  # the output acting at t: u_seq[i] for t_i + s <= t < t_i+1 + s
                i_sw = k * T + (delay_shift_s % T)  # in [t_k, t_k+1): the switch time inside this sample
                i_b = int(round((i_sw - delay_shift_s) / T))  # the output acting after the switch

                def out(i: int) -> float:
                    return float(u_seq[i, p]) if 0 <= i < len(u_seq) else 0.0

                pieces = [(k * T, i_sw, out(i_b - 1)), (i_sw, (k + 1) * T, out(i_b))]
            for t_a, t_b, uu in pieces:
                if t_b > t_a:
                    z = solve_ivp(rhs, (t_a, t_b), z, method="DOP853", rtol=rtol, atol=atol, args=(uu,)).y[:, -1]
    return y, q
