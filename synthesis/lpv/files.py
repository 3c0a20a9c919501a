"""The ``.npz`` files of ``synthesis.lpv``: a gridded LPV plant, and an LPV controller (docs/lpv.md).

Plant (``beamctl lpvsyn PLANT.npz``), keys:

============== ============ ==========================================================
``rho``        (N,)         grid of the scheduling parameter, strictly increasing
``A``          (N, n, n)    state matrix at each grid point
``B``          (N, n, m)    inputs [w; u]: the controls are the last ``n_u``
``C``          (N, p, n)    outputs [z; y]: the measurements are the last ``n_y``
``D``          (N, p, m)    feedthrough; D22 (y from u) must be 0
``n_u``        ()           integer
``n_y``        ()           integer
``rate_bounds`` (2,)        [lower, upper] of d rho/dt, lower <= 0 <= upper
``basis``      (N, k)       values of the Lyapunov basis functions at each grid point
``basis_deriv`` (N, k)      their derivatives d/d rho
``meta``       () optional  JSON object string, e.g. {"parameter": "rho", "source": "..."}
============== ============ ==========================================================

Controller (``--out K.npz``, ``beamctl lpvnorm PLANT.npz K.npz``): ``rho`` (N,), ``A`` (N, n_K,
n_K), ``A_rate`` (N, n_K, n_K) (A_K = A + rho_dot A_rate; zero for a rate-independent controller),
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
    if arrays["rho"].ndim != 1 or not 1 <= arrays["rho"].size <= MAX_GRID_POINTS:
        raise LPVError(f"{p}: rho has shape {arrays['rho'].shape}; expected (N,) with 1 <= N <= {MAX_GRID_POINTS}")
    return arrays


def _integer(p, key: str, arr: np.ndarray) -> int:
    if arr.shape != () or arr.dtype.kind not in "iu" and not (arr.dtype.kind == "f" and float(arr) == int(arr)):
        raise LPVError(f"{p}: {key}: expected a 0-d integer array, got dtype {arr.dtype} shape {arr.shape}")
    return int(arr)


def save_plant(plant: GriddedLPV, path: str | os.PathLike[str], meta: dict | None = None) -> pathlib.Path:
    """Write ``plant`` in the documented format (compressed ``.npz``)."""
    p = pathlib.Path(path)
    m = {"parameter": plant.name, **(meta or {})}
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
                          basis_deriv=a["basis_deriv"], name=str(meta.get("parameter", "rho")) or "rho")
    except LPVError as exc:
        raise LPVError(f"{path}: {exc}") from None


def save_controller(result: LPVSynResult, path: str | os.PathLike[str], meta: dict | None = None) -> pathlib.Path:
    """Write the controller of an :func:`lpvsyn` result (with its gamma and a summary in ``meta``)."""
    K = result.controller
    p = pathlib.Path(path)
    m = {"parameter": K.name, "gamma_min": result.gamma_min, "status": result.status, "backoff": result.backoff_used,
         "quadratic": result.quadratic, "constant_R": result.constant_R, **(meta or {})}
    np.savez_compressed(p, rho=K.rho, A=K.A, A_rate=K.A_rate, B=K.B, C=K.C, D=K.D, gamma=np.float64(result.gamma),
                        meta=np.array(json.dumps(m)))
    return p if p.suffix == ".npz" else p.with_name(p.name + ".npz")


def load_controller(path: str | os.PathLike[str]) -> tuple[LPVController, float, dict]:
    """(controller, gamma, meta) from a controller file; raises :class:`LPVError` naming the problem."""
    a = _read(path, CONTROLLER_KEYS)
    N = a["rho"].size
    nk = a["A"].shape[1] if a["A"].ndim == 3 else -1
    for key in ("A", "A_rate", "B", "C", "D"):
        M = a[key]
        if M.ndim != 3 or M.shape[0] != N or not np.all(np.isfinite(M)):
            raise LPVError(f"{path}: {key}: expected a finite (N = {N}, rows, columns) array, got shape {M.shape}")
    if a["A"].shape[1:] != (nk, nk) or a["A_rate"].shape != a["A"].shape or a["B"].shape[1] != nk \
            or a["C"].shape[2] != nk or a["D"].shape[1:] != (a["C"].shape[1], a["B"].shape[2]):
        raise LPVError(f"{path}: inconsistent controller shapes A {a['A'].shape}, A_rate {a['A_rate'].shape}, "
                       f"B {a['B'].shape}, C {a['C'].shape}, D {a['D'].shape}")
    if N > 1 and not np.all(np.diff(a["rho"]) > 0):
        raise LPVError(f"{path}: rho: expected strictly increasing grid points")
    gamma = float(a["gamma"]) if a["gamma"].shape == () else float("nan")
    meta = _meta(a)
    K = LPVController(rho=np.asarray(a["rho"], dtype=float), A=a["A"], B=a["B"], C=a["C"], D=a["D"], A_rate=a["A_rate"],
                      name=str(meta.get("parameter", "rho")))
    return K, gamma, meta
