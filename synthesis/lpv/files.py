"""The ``.npz`` files of ``synthesis.lpv``: a gridded LPV plant, and an LPV controller (docs/lpv.md).

Plant (``beamctl lpvsyn PLANT.npz``), keys:

============== ============ ==========================================================
``rho``        (N,)         grid of the scheduling parameter, strictly increasing; (N, p) for p
                            parameters, a distinct grid point a row
``A``          (N, n, n)    state matrix at each grid point
``B``          (N, n, m)    inputs [w; u]: the controls are the last ``n_u``
``C``          (N, p, n)    outputs [z; y]: the measurements are the last ``n_y``
``D``          (N, p, m)    feedthrough; D22 (y from u) must be 0
``n_u``        ()           integer
``n_y``        ()           integer
``rate_bounds`` (2,)        [lower, upper] of d rho/dt, lower <= 0 <= upper; (p, 2), a row per parameter
``basis``      (N, k)       values of the Lyapunov basis functions at each grid point
``basis_deriv`` (N, k)      their derivatives d/d rho; (N, k, p) for p parameters (d/d rho_j last)
``meta``       () optional  JSON object string, e.g. {"parameter": "rho", "source": "..."} (for p
                            parameters "parameter" may be a list of p names)
============== ============ ==========================================================

Controller (``--out K.npz``, ``beamctl lpvnorm PLANT.npz K.npz``): ``rho`` (N,) or (N, p), ``A`` (N, n_K,
n_K), ``A_rate`` (N, n_K, n_K) (A_K = A + rho_dot A_rate; zero for a rate-independent controller), for p
parameters (N, n_K, n_K, p) (A_K = A + sum_j rho_dot_j A_rate[..., j]),
``B`` (N, n_K, n_y), ``C`` (N, n_u, n_K), ``D`` (N, n_u, n_y), ``gamma`` (), ``meta`` (JSON).

Both are read with the controller artifact's bounded reader (``rt_core.artifact.read_npz_bounded``:
no pickles, sizes checked before anything is decompressed) and then validated in full; every
refusal names the key and what is accepted.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import numpy as np

from rt_core.artifact import ArtifactError, ArtifactLimits, read_npz_bounded
from synthesis.lpv.syn import LPVController, LPVSynResult
from synthesis.lpv.system import GriddedLPV, LPVError

__all__ = ["save_plant", "load_plant", "save_controller", "load_controller", "PLANT_KEYS", "CONTROLLER_KEYS",
           "LPV_FILE_LIMITS", "MAX_GRID_POINTS", "MAX_BASIS"]

PLANT_KEYS = frozenset({"rho", "A", "B", "C", "D", "n_u", "n_y", "rate_bounds", "basis", "basis_deriv"})
CONTROLLER_KEYS = frozenset({"rho", "A", "A_rate", "B", "C", "D", "gamma"})
#: file limits: 64 MiB on disk and unpacked (the artifact's), at most 256 states, 1000 grid points, 64 basis functions
LPV_FILE_LIMITS = ArtifactLimits()
MAX_STATES = 256
MAX_GRID_POINTS = 1000
MAX_BASIS = 64
MAX_PARAMS = 16


def _meta(arrays: dict) -> dict:
    if "meta" not in arrays:
        return {}
    try:
        meta = json.loads(str(arrays["meta"]))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise LPVError(f"meta: expected a JSON object string, got invalid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise LPVError(f"meta: expected a JSON object, got {type(meta).__name__}")
    return meta


def _read(path: str | os.PathLike[str], keys: frozenset[str]) -> dict[str, Any]:
    p = pathlib.Path(path)
    if not p.is_file():
        raise LPVError(f"{p}: no such file")
    try:
        arrays = read_npz_bounded(p, allowed=keys | {"meta"}, required=keys, limits=LPV_FILE_LIMITS)
    except ArtifactError as exc:
        raise LPVError(f"{p}: {exc}") from None
    for key in ("A", "B", "C", "A_rate"):
        if key in arrays and arrays[key].ndim == 3 and max(arrays[key].shape[1:]) > MAX_STATES:
            raise LPVError(f"{p}: {key} has shape {arrays[key].shape}; expected at most {MAX_STATES} states")
    rho = arrays["rho"]
    if rho.ndim not in (1, 2) or not 1 <= rho.shape[0] <= MAX_GRID_POINTS \
            or (rho.ndim == 2 and not 1 <= rho.shape[1] <= MAX_PARAMS):
        raise LPVError(f"{p}: rho has shape {rho.shape}; expected (N,) for one parameter or (N, p) for p, with "
                       f"1 <= N <= {MAX_GRID_POINTS} and p <= {MAX_PARAMS}")
    return arrays


def _integer(p, key: str, arr: np.ndarray) -> int:
    if arr.shape != () or arr.dtype.kind not in "iu" and not (arr.dtype.kind == "f" and float(arr) == int(arr)):
        raise LPVError(f"{p}: {key}: expected a 0-d integer array, got dtype {arr.dtype} shape {arr.shape}")
    return int(arr)


def _names(meta: dict):
    """The parameter name(s) of ``meta``: a string, or a list of strings for several parameters."""
    name = meta.get("parameter", "rho")
    if isinstance(name, list) and all(isinstance(x, str) for x in name):
        return tuple(name)
    return str(name) or "rho"


def save_plant(plant: GriddedLPV, path: str | os.PathLike[str], meta: dict | None = None) -> pathlib.Path:
    """Write ``plant`` in the documented format (compressed ``.npz``)."""
    p = pathlib.Path(path)
    m = {"parameter": plant.name if isinstance(plant.name, str) else list(plant.name), **(meta or {})}
    np.savez_compressed(p, rho=plant.rho, A=plant.A, B=plant.B, C=plant.C, D=plant.D, n_u=np.int64(plant.n_u),
                        n_y=np.int64(plant.n_y), rate_bounds=plant.rate_bounds, basis=plant.basis,
                        basis_deriv=plant.basis_deriv, meta=np.array(json.dumps(m)))
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def load_plant(path: str | os.PathLike[str]) -> GriddedLPV:
    """Read and validate a plant file; raises :class:`LPVError` naming the problem."""
    a = _read(path, PLANT_KEYS)
    if a["basis"].ndim != 2 or a["basis"].shape[1] > MAX_BASIS:
        raise LPVError(f"{path}: basis has shape {a['basis'].shape}; expected (N, k) with k <= {MAX_BASIS}")
    meta = _meta(a)
    try:
        return GriddedLPV(rho=a["rho"], A=a["A"], B=a["B"], C=a["C"], D=a["D"], n_u=_integer(path, "n_u", a["n_u"]),
                          n_y=_integer(path, "n_y", a["n_y"]), rate_bounds=a["rate_bounds"], basis=a["basis"],
                          basis_deriv=a["basis_deriv"], name=_names(meta))
    except LPVError as exc:
        raise LPVError(f"{path}: {exc}") from None


def save_controller(result: LPVSynResult, path: str | os.PathLike[str], meta: dict | None = None) -> pathlib.Path:
    """Write the controller of an :func:`lpvsyn` result (with its gamma and a summary in ``meta``)."""
    K = result.controller
    p = pathlib.Path(path)
    m = {"parameter": K.name if isinstance(K.name, str) else list(K.name), "gamma_min": result.gamma_min, "status": result.status, "backoff": result.backoff_used,
         "quadratic": result.quadratic, "constant_R": result.constant_R, **(meta or {})}
    np.savez_compressed(p, rho=K.rho, A=K.A, A_rate=K.A_rate, B=K.B, C=K.C, D=K.D, gamma=np.float64(result.gamma),
                        meta=np.array(json.dumps(m)))
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def load_controller(path: str | os.PathLike[str]) -> tuple[LPVController, float, dict]:
    """(controller, gamma, meta) from a controller file; raises :class:`LPVError` naming the problem."""
    a = _read(path, CONTROLLER_KEYS)
    N = a["rho"].shape[0]
    n_p = 1 if a["rho"].ndim == 1 else a["rho"].shape[1]
    nk = a["A"].shape[1] if a["A"].ndim == 3 else -1
    for key in ("A", "A_rate", "B", "C", "D"):
        M = a[key]
        if M.ndim != 3 + (key == "A_rate" and n_p > 1) or M.shape[0] != N or not np.all(np.isfinite(M)):
            raise LPVError(f"{path}: {key}: expected a finite (N = {N}, rows, columns"
                           + (f", p = {n_p}" if key == "A_rate" and n_p > 1 else "") + f") array, got shape {M.shape}")
    if a["A"].shape[1:] != (nk, nk) or a["A_rate"].shape != a["A"].shape + ((n_p,) if n_p > 1 else ()) \
            or a["B"].shape[1] != nk \
            or a["C"].shape[2] != nk or a["D"].shape[1:] != (a["C"].shape[1], a["B"].shape[2]):
        raise LPVError(f"{path}: inconsistent controller shapes A {a['A'].shape}, A_rate {a['A_rate'].shape}, "
                       f"B {a['B'].shape}, C {a['C'].shape}, D {a['D'].shape}")
    if n_p == 1 and N > 1 and not np.all(np.diff(a["rho"]) > 0):
        raise LPVError(f"{path}: rho: expected strictly increasing grid points")
    if n_p > 1 and (not np.all(np.isfinite(a["rho"])) or len(np.unique(a["rho"], axis=0)) != N):
        raise LPVError(f"{path}: rho: expected {N} distinct, finite grid points (rows)")
    gamma = float(a["gamma"]) if a["gamma"].shape == () else float("nan")
    meta = _meta(a)
    K = LPVController(rho=np.asarray(a["rho"], dtype=float), A=a["A"], B=a["B"], C=a["C"], D=a["D"], A_rate=a["A_rate"],
                      name=_names(meta))
    return K, gamma, meta
