"""A gridded linear parameter-varying (LPV) system: state-space data on a grid of the parameter rho.

    x' = A(rho) x + B(rho) [w; u],   [z; y] = C(rho) x + D(rho) [w; u]

with the controls ``u`` the last ``n_u`` inputs and the measurements ``y`` the last ``n_y``
outputs (the convention of LPVTools' ``lpvsyn(P, nmeas, ncon)`` and of python-control's
``hinfsyn``). The parameter's rate is bounded, ``rate_bounds[0] <= d rho/dt <= rate_bounds[1]``,
and the parameter-dependent Lyapunov matrices of the synthesis and analysis LMIs are
``X(rho) = sum_k basis[i, k] X_k`` at grid point i, with ``d X/dt = rho_dot sum_k
basis_deriv[i, k] X_k``. A constant basis (one function, derivative 0) is quadratic stability:
the rate bound does not enter.

Several parameters: ``rho`` (N, p), one grid point a row (the points of a tensor grid, or any set of
points), ``rate_bounds`` (p, 2), ``basis_deriv`` (N, k, p) with ``basis_deriv[i, k, j]`` = d basis_k /
d rho_j at point i; the rate term of the LMIs is then ``sum_j nu_j dX/drho_j`` at every vertex nu of
the rate box. One parameter keeps ``rho`` (N,), ``rate_bounds`` (2,), ``basis_deriv`` (N, k): the
parameter axis is the last one, and for p = 1 it is dropped.

Between the grid points (:meth:`GriddedLPV.at`, ``LPVController.at``): one parameter, piecewise-affine
interpolation between the two neighbouring points (the runtime's rule, ``rt_core.schedule``); several
on a tensor grid, multilinear interpolation in the grid cell (the same rule along each axis); scattered
points, only the grid points themselves.
"""

from __future__ import annotations

import bisect
import functools
import itertools
from dataclasses import dataclass, replace
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from rt_core.schedule import PiecewiseAffine
from synthesis.lpv.core import Vertex

__all__ = ["GriddedLPV", "LPVError", "constant_basis", "affine_basis", "trig_basis", "additive_basis", "tensor_grid",
           "GridInterpolant", "diagonal_scaling"]


class LPVError(ValueError):
    """A gridded LPV system (or its file) that is not what the functions accept; the message says what is."""


def constant_basis(rho: NDArray) -> tuple[NDArray, NDArray]:
    """Basis {1}: one Lyapunov matrix for all rho (quadratic stability; the rate bound is ignored).

    ``rho`` (N,) gives derivatives (N, 1); (N, p) with p > 1 gives (N, 1, p)."""
    rho = np.asarray(rho, dtype=float)
    n = len(rho)
    if rho.ndim == 2 and rho.shape[1] > 1:
        return np.ones((n, 1)), np.zeros((n, 1, rho.shape[1]))
    return np.ones((n, 1)), np.zeros((n, 1))


def affine_basis(rho: NDArray) -> tuple[NDArray, NDArray]:
    """Basis {1, rho} with derivatives {0, 1}."""
    rho = np.asarray(rho, dtype=float)
    return np.column_stack([np.ones_like(rho), rho]), np.column_stack([np.zeros_like(rho), np.ones_like(rho)])


def trig_basis(rho: NDArray) -> tuple[NDArray, NDArray]:
    """Basis {1, cos rho, sin rho} with derivatives {0, -sin rho, cos rho} (Wu et al. 1996, LPVTools' tutorial)."""
    rho = np.asarray(rho, dtype=float)
    return (np.column_stack([np.ones_like(rho), np.cos(rho), np.sin(rho)]),
            np.column_stack([np.zeros_like(rho), -np.sin(rho), np.cos(rho)]))


def additive_basis(*per_parameter: Callable[[NDArray], tuple[NDArray, NDArray]] | None
                   ) -> Callable[[NDArray], tuple[NDArray, NDArray]]:
    """A basis on (N, p) points from one one-parameter basis per parameter (None: no function of it).

    The functions are {1} and, for each parameter j, the non-constant functions of ``per_parameter[j]``
    evaluated on rho_j (each of :func:`constant_basis`, :func:`affine_basis`, :func:`trig_basis` starts
    with the constant 1, which is kept once). ``additive_basis(trig_basis, None)`` is {1, cos rho_1,
    sin rho_1}: a basis that does not depend on the second parameter. Returns the basis function
    (values (N, k), derivatives (N, k, p)), for ``basis=``.
    """
    def basis(rho: NDArray) -> tuple[NDArray, NDArray]:
        rho = np.asarray(rho, dtype=float)
        if rho.ndim != 2 or rho.shape[1] != len(per_parameter):
            raise LPVError(f"additive_basis of {len(per_parameter)} parameters: expected points of shape "
                           f"(N, {len(per_parameter)}), got {rho.shape}")
        n, p = rho.shape
        values, derivs = [np.ones((n, 1))], [np.zeros((n, 1, p))]
        for j, f in enumerate(per_parameter):
            if f is None:
                continue
            v, d = (np.asarray(a, dtype=float) for a in f(rho[:, j]))
            keep = [c for c in range(v.shape[1]) if np.any(d[:, c]) or not np.all(v[:, c] == 1.0)]
            values.append(v[:, keep])
            dj = np.zeros((n, len(keep), p))
            dj[:, :, j] = d[:, keep]
            derivs.append(dj)
        return np.concatenate(values, axis=1), np.concatenate(derivs, axis=1)

    return basis


def tensor_grid(*axes: Sequence[float]) -> NDArray[np.float64]:
    """The points (N, p) of the tensor grid of ``axes`` (each strictly increasing), the last axis fastest
    (row ``i_1 n_2 ... n_p + ... + i_p``, numpy's C order): the order of a nested list ``systems[i_1][i_2]...``."""
    arrs = [np.asarray(a, dtype=float).ravel() for a in axes]
    for j, a in enumerate(arrs):
        if a.size < 1 or (a.size > 1 and not np.all(np.diff(a) > 0)):
            raise LPVError(f"tensor_grid: axis {j}: expected strictly increasing values, got {a.tolist()}")
    mesh = np.meshgrid(*arrs, indexing="ij")
    return np.column_stack([m.ravel() for m in mesh])


class GridInterpolant:
    """Named arrays given at grid points, evaluated between them by the runtime's rule.

    - One parameter (``points`` (N,)): piecewise affine between the two neighbouring points, exactly
      ``rt_core.schedule.PiecewiseAffine.through`` (extrapolated with the end segment outside the grid).
    - Several on a tensor grid (``points`` (N, p), every combination of the axes' values once, any
      row order): multilinear in the grid cell, the weights prod_j (1 - t_j or t_j), t_j the position
      along axis j by the same segment rule (so p = 1 would be the rule above). An axis with one value
      is constant.
    - Scattered points: only the grid points themselves; elsewhere :class:`LPVError`.
    """

    def __init__(self, points: NDArray, arrays: Mapping[str, NDArray]):
        pts = np.asarray(points, dtype=float)
        self.points = pts
        self.names = tuple(arrays)
        self._arrays = {k: np.asarray(v, dtype=float) for k, v in arrays.items()}
        self._pa = None
        self._axes = self._lookup = None
        if pts.ndim == 1:
            if len(pts) > 1:
                self._pa = PiecewiseAffine.through(pts, [{k: v[i] for k, v in self._arrays.items()}
                                                         for i in range(len(pts))])
            return
        axes = [np.unique(pts[:, j]) for j in range(pts.shape[1])]
        if int(np.prod([len(a) for a in axes])) == len(pts):
            idx = np.column_stack([np.searchsorted(a, pts[:, j]) for j, a in enumerate(axes)])
            lookup = np.full([len(a) for a in axes], -1, dtype=int)
            lookup[tuple(idx.T)] = np.arange(len(pts))
            if np.all(lookup >= 0):
                self._axes, self._lookup = axes, lookup

    @property
    def tensor(self) -> bool:
        """True when the points (p > 1) form a tensor grid (or p = 1)."""
        return self.points.ndim == 1 or self._axes is not None

    @property
    def axes(self) -> tuple[NDArray, ...] | None:
        """The values along each axis of a tensor grid; None for scattered points."""
        return (self.points,) if self.points.ndim == 1 else (tuple(self._axes) if self._axes is not None else None)

    def weights(self, rho) -> list[tuple[int, float]]:
        """(grid point, weight) pairs whose weighted sum is the value at ``rho`` (p > 1)."""
        r = np.asarray(rho, dtype=float).ravel()
        p = self.points.shape[1]
        if r.shape != (p,):
            raise LPVError(f"rho: expected {p} parameter values, got shape {np.shape(rho)}")
        if self._axes is None:
            hit = np.flatnonzero(np.all(self.points == r, axis=1))
            if hit.size:
                return [(int(hit[0]), 1.0)]
            raise LPVError(f"rho = {r.tolist()} is not one of the {len(self.points)} grid points, and the points do "
                           f"not form a tensor grid: between the points, values are defined for one parameter "
                           f"(piecewise affine) and for tensor grids of several (multilinear); give the plant on a "
                           f"tensor grid (tensor_grid(axis_1, ..., axis_p)) or evaluate at the grid points")
        cell, frac = [], []
        for a, x in zip(self._axes, r):
            if len(a) == 1:
                cell.append(0); frac.append(0.0)
                continue
            s = bisect.bisect_right(a[1:-1].tolist(), float(x))
            cell.append(s); frac.append((float(x) - a[s]) / (a[s + 1] - a[s]))
        out = []
        for bits in itertools.product((0, 1), repeat=p):
            w = 1.0
            for b, t in zip(bits, frac):
                w *= t if b else 1.0 - t
            if w != 0.0:
                out.append((int(self._lookup[tuple(c + b for c, b in zip(cell, bits))]), w))
        return out

    def at(self, rho, names: Sequence[str] | None = None) -> tuple[NDArray, ...]:
        """The arrays ``names`` (default all) at ``rho``: a number (p = 1) or p values."""
        names = self.names if names is None else tuple(names)
        if self.points.ndim == 1:
            if self._pa is None:
                return tuple(np.array(self._arrays[k][0]) for k in names)
            return self._pa.at(float(np.asarray(rho, dtype=float).reshape(())), names)
        ws = self.weights(rho)
        return tuple(sum(w * self._arrays[k][i] for i, w in ws) for k in names)


def diagonal_scaling(systems: Sequence[tuple]) -> NDArray[np.float64]:
    """State scaling d (x = diag(d) x~) that balances |A|, |B|, |C| summed over ``systems`` (A, B, C, ...).

    LAPACK's balancing (``scipy.linalg.matrix_balance``, powers of 2, so exact) of the padded
    [[A, B], [C, 0]]: rows and columns of similar size, which the conic solver needs (the Wu et al.
    closed loop has states 2^-3 to 2^13 apart; balanced, Clarabel certifies levels it failed on).
    """
    import scipy.linalg

    A0, B0, C0 = systems[0][:3]
    n, m, p = A0.shape[0], B0.shape[1], C0.shape[0]
    k = n + max(m, p)
    M = np.zeros((k, k))
    for sys in systems:
        A, B, C = sys[:3]
        M[:n, :n] += np.abs(A)
        M[:n, n:n + m] += np.abs(B)
        M[n:n + p, :n] += np.abs(C)
    _, (scale, _) = scipy.linalg.matrix_balance(M, permute=False, separate=True)
    return scale[:n] / scale[n:].max() if k > n and scale[n:].max() > 0 else scale[:n]


def _array(name: str, value: Any, ndim: int | tuple[int, ...], shapes: str = "") -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LPVError(f"{name}: expected a real array, got {type(value).__name__} ({exc})") from None
    if arr.ndim not in ((ndim,) if isinstance(ndim, int) else ndim):
        raise LPVError(f"{name}: expected {shapes or f'{ndim} dimensions'}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise LPVError(f"{name}: expected finite numbers, got {arr[idx]} at index {idx}")
    arr.setflags(write=False)
    return arr


def _readonly(arr: NDArray) -> NDArray:
    arr = np.array(arr)
    arr.setflags(write=False)
    return arr


def _count(name: str, value: Any, upper: int) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        if isinstance(value, np.ndarray) and value.shape == () and np.issubdtype(value.dtype, np.integer):
            value = int(value)
        else:
            raise LPVError(f"{name}: expected an integer, got {value!r}")
    if not 1 <= int(value) <= upper:
        raise LPVError(f"{name}: expected an integer in [1, {upper}], got {int(value)}")
    return int(value)


@dataclass(frozen=True)
class GriddedLPV:
    """State-space data of an LPV system at the grid points ``rho`` (see the module docstring).

    Attributes
    ----------
    rho
        (N,) strictly increasing grid of the scheduling parameter (its own unit, e.g. rad or N); or, for
        p > 1 parameters, (N, p): one distinct point a row (a tensor grid, :func:`tensor_grid`, or any points).
    A, B, C, D
        (N, n, n), (N, n, m), (N, p, n), (N, p, m): the system at each grid point.
    n_u, n_y
        Number of controls (the last ``n_u`` inputs) and of measurements (the last ``n_y`` outputs),
        each at least 1 and fewer than the inputs / outputs (a plant, not a closed loop: ``lpvnorm``
        closes it with a controller).
    rate_bounds
        (2,) ``[lower, upper]`` bound on d rho/dt (unit of rho per s); lower <= 0 <= upper. (p, 2) for p > 1,
        a row per parameter.
    basis, basis_deriv
        (N, k): values and d/drho of the k basis functions of the Lyapunov matrices at each point;
        for p > 1 ``basis_deriv`` is (N, k, p), ``[i, k, j]`` = d basis_k / d rho_j.
    name
        The parameter's name, for reports (``"rho"``, ``"F_x"``); for p > 1 a tuple of p names, or one
        name (the parameters are then ``name[0]``, ``name[1]``, ...).
    """

    rho: NDArray[np.float64]
    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    D: NDArray[np.float64]
    n_u: int
    n_y: int
    rate_bounds: NDArray[np.float64]
    basis: NDArray[np.float64]
    basis_deriv: NDArray[np.float64]
    name: str = "rho"

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        rho = _array("rho", self.rho, (1, 2), "shape (N,) for one parameter or (N, p) for p, a grid point a row")
        if rho.ndim == 2 and rho.shape[1] == 1:  # (N, 1) is one parameter
            rho = _readonly(rho[:, 0])
        set_(self, "rho", rho)
        p = 1 if rho.ndim == 1 else rho.shape[1]
        for key in "ABCD":
            set_(self, key, _array(key, getattr(self, key), 3))
        rb = _array("rate_bounds", self.rate_bounds, (1, 2), "shape (2,) for one parameter or (p, 2) for p")
        if p == 1 and rb.shape == (1, 2):
            rb = _readonly(rb[0])
        set_(self, "rate_bounds", rb)
        set_(self, "basis", _array("basis", self.basis, 2))
        bd = _array("basis_deriv", self.basis_deriv, (2, 3), "shape (N, k) for one parameter or (N, k, p) for p")
        if p == 1 and bd.ndim == 3 and bd.shape[2] == 1:
            bd = _readonly(bd[:, :, 0])
        set_(self, "basis_deriv", bd)
        N = len(self.rho)
        if N < 1:
            raise LPVError("rho: expected at least one grid point, got none")
        if p == 1 and N > 1 and not np.all(np.diff(self.rho) > 0):
            raise LPVError(f"rho: expected strictly increasing grid points, got {self.rho.tolist()}")
        if p > 1 and len(np.unique(self.rho, axis=0)) != N:
            _, first, counts = np.unique(self.rho, axis=0, return_index=True, return_counts=True)
            dup = self.rho[first[np.argmax(counts > 1)]]
            raise LPVError(f"rho: expected {N} distinct grid points (rows of the (N, p) = {self.rho.shape} array), "
                           f"got {dup.tolist()} more than once")
        n = self.A.shape[1]
        if self.A.shape != (N, n, n):
            raise LPVError(f"A: expected shape (N, n, n) = ({N}, n, n) for {N} grid points, got {self.A.shape}")
        if n < 1:
            raise LPVError("A: expected at least one state, got n = 0")
        m, q = self.B.shape[2], self.C.shape[1]
        for key, shape in (("B", (N, n, m)), ("C", (N, q, n)), ("D", (N, q, m))):
            if getattr(self, key).shape != shape:
                raise LPVError(f"{key}: expected shape {shape} (N grid points, n = {n} states, m = {m} inputs, "
                               f"p = {q} outputs), got {getattr(self, key).shape}")
        set_(self, "n_u", _count("n_u", self.n_u, m))
        set_(self, "n_y", _count("n_y", self.n_y, q))
        if self.n_u >= m:
            raise LPVError(f"n_u: expected fewer controls than inputs ({m}): at least one exogenous input w, "
                           f"got n_u = {self.n_u}")
        if self.n_y >= q:
            raise LPVError(f"n_y: expected fewer measurements than outputs ({q}): at least one performance "
                           f"output z, got n_y = {self.n_y}")
        if p == 1:
            if self.rate_bounds.shape != (2,) or not self.rate_bounds[0] <= 0 <= self.rate_bounds[1]:
                raise LPVError(f"rate_bounds: expected [lower, upper] with lower <= 0 <= upper (d{self.name}/dt), "
                               f"got {self.rate_bounds.tolist()}")
        elif self.rate_bounds.shape != (p, 2) or not np.all((self.rate_bounds[:, 0] <= 0) & (self.rate_bounds[:, 1] >= 0)):
            raise LPVError(f"rate_bounds: expected shape (p, 2) = ({p}, 2), a row [lower, upper] with lower <= 0 <= "
                           f"upper per parameter, got {self.rate_bounds.tolist()}")
        k = self.basis.shape[1] if self.basis.ndim == 2 else 0
        if self.basis.shape != (N, k) or k < 1:
            raise LPVError(f"basis: expected shape (N, k) = ({N}, k >= 1), got {self.basis.shape}")
        want = (N, k) if p == 1 else (N, k, p)
        if self.basis_deriv.shape != want:
            raise LPVError(f"basis_deriv: expected shape {'(N, k)' if p == 1 else '(N, k, p)'} = {want} for {N} "
                           f"points, k = {k} basis functions" + ("" if p == 1 else f" and p = {p} parameters")
                           + f", got {self.basis_deriv.shape}")
        if not np.all(np.abs(self.basis).max(axis=1) > 0):
            i = int(np.argmin(np.abs(self.basis).max(axis=1)))
            raise LPVError(f"basis: every grid point needs a non-zero basis function, all are 0 at "
                           f"{self.point_text(i)}")
        name = self.name
        if isinstance(name, (tuple, list)) and len(name) == 1:
            name = name[0]
        if isinstance(name, (tuple, list)) and p > 1 and len(name) == p and all(isinstance(x, str) and x for x in name):
            set_(self, "name", tuple(name))
        elif isinstance(name, str) and name:
            set_(self, "name", name)
        else:
            raise LPVError(f"name: expected a non-empty string" + (f" or a tuple of {p}" if p > 1 else "")
                           + f", got {self.name!r}")

    # --- sizes and partition ---
    @property
    def n_points(self) -> int:
        return len(self.rho)

    @property
    def n_states(self) -> int:
        return self.A.shape[1]

    @property
    def n_w(self) -> int:
        return self.B.shape[2] - self.n_u

    @property
    def n_z(self) -> int:
        return self.C.shape[1] - self.n_y

    @property
    def n_basis(self) -> int:
        return self.basis.shape[1]

    @property
    def n_params(self) -> int:
        """Number of scheduling parameters p (``rho`` (N,) is p = 1)."""
        return 1 if self.rho.ndim == 1 else self.rho.shape[1]

    @property
    def names(self) -> tuple[str, ...]:
        """The parameters' names (p of them)."""
        p = self.n_params
        if not isinstance(self.name, str):
            return tuple(self.name)
        return (self.name,) if p == 1 else tuple(f"{self.name}[{j}]" for j in range(p))

    @property
    def points(self) -> NDArray[np.float64]:
        """The grid points as (N, p) (a column for one parameter)."""
        return self.rho.reshape(len(self.rho), -1)

    def point_text(self, i: int) -> str:
        """Grid point i for messages: ``rho = 0.5`` or ``(a, b) = (0.5, 1)``."""
        if self.n_params == 1:
            return f"{self.names[0]} = {float(self.rho[i]):g}"
        return f"({', '.join(self.names)}) = ({', '.join(f'{float(x):g}' for x in self.rho[i])})"

    @property
    def quadratic(self) -> bool:
        """True when every basis derivative is 0: the Lyapunov matrix cannot change with rho(t)."""
        return not np.any(self.basis_deriv)

    @property
    def rates(self) -> tuple:
        """The rates at which the LMIs are imposed: both bounds (the LMIs are affine in d rho/dt), one if equal.

        One parameter: numbers. Several: the vertices of the rate box as (p,) arrays, 2^p of them (a
        parameter whose bounds are equal contributes one value), in ``itertools.product`` order. A basis
        with zero derivatives: (0.0,), no rate term."""
        if self.quadratic:
            return (0.0,)
        if self.n_params == 1:
            lo, hi = (float(r) for r in self.rate_bounds)
            return (lo,) if lo == hi else (lo, hi)
        per = [(float(lo),) if lo == hi else (float(lo), float(hi)) for lo, hi in self.rate_bounds]
        out = []
        for v in itertools.product(*per):
            nu = np.array(v)
            nu.setflags(write=False)
            out.append(nu)
        return tuple(out)

    def partition(self, i: int) -> Vertex:
        """The generalised plant at grid point i split into (w, u; z, y); D22 must be 0 (raises otherwise)."""
        return self._split(self.A[i], self.B[i], self.C[i], self.D[i], self.point_text(i))

    def partition_at(self, rho) -> Vertex:
        """:meth:`partition` between grid points: the plant of :meth:`at` (the between-point rule) split."""
        return self._split(*self.at(rho), f"{self.names[0] if self.n_params == 1 else 'rho'} = {rho}")

    def _split(self, A, B, C, D, where: str) -> Vertex:
        nw, nz = self.n_w, self.n_z
        D22 = D[nz:, nw:]
        if np.any(D22):
            raise LPVError(f"D22 (measurements from controls) must be 0 for lpvsyn, got max |D22| = "
                           f"{np.abs(D22).max():.3g} at {where}; absorb it into the "
                           f"controller (u -> y feedthrough loop transformation) first")
        return Vertex(A=np.array(A), B1=np.array(B[:, :nw]), B2=np.array(B[:, nw:]),
                      C1=np.array(C[:nz]), C2=np.array(C[nz:]), D11=np.array(D[:nz, :nw]),
                      D12=np.array(D[:nz, nw:]), D21=np.array(D[nz:, :nw]))

    def partitions(self) -> list[Vertex]:
        return [self.partition(i) for i in range(self.n_points)]

    # --- variants ---
    def with_basis(self, basis: NDArray, basis_deriv: NDArray) -> "GriddedLPV":
        return replace(self, basis=basis, basis_deriv=basis_deriv)

    def with_rate_bounds(self, lower, upper) -> "GriddedLPV":
        """The same plant with other rate bounds: numbers (p = 1) or p of each."""
        if self.n_params == 1:
            return replace(self, rate_bounds=np.array([lower, upper], dtype=float))
        p = self.n_params
        return replace(self, rate_bounds=np.column_stack([np.broadcast_to(np.asarray(lower, dtype=float), (p,)),
                                                          np.broadcast_to(np.asarray(upper, dtype=float), (p,))]))

    def quadratic_variant(self) -> "GriddedLPV":
        """The same plant with the constant basis: the arbitrary-rate (quadratic) problem."""
        return replace(self, basis=np.ones((self.n_points, 1)),
                       basis_deriv=np.zeros((self.n_points, 1) + ((self.n_params,) if self.n_params > 1 else ())))

    @functools.cached_property
    def _interpolant(self) -> GridInterpolant:
        return GridInterpolant(self.rho, {k: getattr(self, k) for k in "ABCD"})

    def at(self, rho) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """(A, B, C, D) at ``rho`` (a number, or p values), between the grid points by the rule of the
        module docstring (piecewise affine for one parameter, multilinear on a tensor grid)."""
        return self._interpolant.at(rho)

    def frozen(self, i: int):
        """The system at grid point i as a python-control ``StateSpace``."""
        import control

        return control.ss(self.A[i], self.B[i], self.C[i], self.D[i])

    # --- constructors ---
    @classmethod
    def from_arrays(cls, rho, A, B, C, D, *, n_u: int, n_y: int, rate_bounds=None,
                    basis: Callable[[NDArray], tuple[NDArray, NDArray]] | tuple | None = None,
                    name: str = "rho") -> "GriddedLPV":
        """From stacked arrays; ``basis`` a function of the grid (e.g. :func:`trig_basis`; for p > 1 of the
        (N, p) points, e.g. :func:`additive_basis`), a ``(values, derivatives)`` pair of (N, k) and (N, k)
        or (N, k, p) arrays, or None for the constant basis. ``rate_bounds`` None: 0 for every parameter."""
        rho = np.asarray(rho, dtype=float)
        if rate_bounds is None:
            rate_bounds = np.zeros(2) if rho.ndim == 1 or rho.shape[1] == 1 else np.zeros((rho.shape[1], 2))
        values, derivs = _basis_arrays(basis, rho)
        return cls(rho=rho, A=A, B=B, C=C, D=D, n_u=n_u, n_y=n_y, rate_bounds=np.asarray(rate_bounds, dtype=float),
                   basis=values, basis_deriv=derivs, name=name)

    @classmethod
    def from_function(cls, f: Callable[[float], Sequence[NDArray]], rho, **kwargs) -> "GriddedLPV":
        """``f(rho) -> (A, B, C, D)`` evaluated at every grid point (a number for one parameter, a (p,)
        array for several); keyword arguments as :meth:`from_arrays`."""
        rho = np.asarray(rho, dtype=float)
        one = rho.ndim == 1 or rho.shape[1] == 1
        args = [float(r) for r in rho.ravel()] if one else [np.array(r) for r in rho]
        mats = [tuple(np.asarray(M, dtype=float) for M in f(r)) for r in args]
        for r, m in zip(args, mats):
            where = f"{r:g}" if one else str(r.tolist())
            if len(m) != 4:
                raise LPVError(f"f({where}) returned {len(m)} matrices; expected (A, B, C, D)")
            if any(M.shape != M0.shape for M, M0 in zip(m, mats[0])):
                raise LPVError(f"f({where}) returned shapes {[M.shape for M in m]}, expected "
                               f"{[M.shape for M in mats[0]]} as at the first grid point")
        return cls.from_arrays(rho, *(np.stack([m[j] for m in mats]) for j in range(4)), **kwargs)

    @classmethod
    def from_statespace(cls, systems: Any, rho: Any = None, **kwargs) -> "GriddedLPV":
        """From python-control ``StateSpace`` objects, one per grid point (continuous time, same sizes).

        ``systems`` is one of:

        - a list of N systems, with ``rho`` (N,) or (N, p), the points in the same order;
        - a nested list ``systems[i_1][i_2]...`` on a tensor grid, with ``rho`` the p axes
          ``(axis_1, ..., axis_p)`` (the points are :func:`tensor_grid` of them);
        - a dict ``{point: system}``, a number or a tuple of p numbers per key, ``rho`` omitted (the
          points sorted).

        E.g. the weights and the plant joined by ``control.interconnect`` at each grid point. The
        systems' input and output names (python-control's labels), when they have them, must be the same
        at every point: the LMIs and the interpolation need one signal order and one set of state
        coordinates (build every point from the same interconnection; a ``TransferFunction`` is refused,
        because its realisation could change from point to point). Keyword arguments as :meth:`from_arrays`.
        """
        systems, rho = _flatten_systems(systems, rho)
        n_pts = len(np.asarray(rho, dtype=float))
        if len(systems) != n_pts:
            raise LPVError(f"expected one StateSpace per grid point ({n_pts}), got {len(systems)}")
        labels = None
        for j, s in enumerate(systems):
            if type(s).__name__ == "TransferFunction":
                raise LPVError(f"systems[{j}]: expected a StateSpace, got a TransferFunction: convert the whole "
                               f"interconnection with one realisation at every point (control.ss of each block, "
                               f"then control.interconnect), so the state coordinates agree between points")
            if not all(hasattr(s, k) for k in "ABCD"):
                raise LPVError(f"systems[{j}]: expected a python-control StateSpace, got {type(s).__name__}")
            if getattr(s, "dt", 0) not in (0, None):
                raise LPVError(f"systems[{j}]: expected a continuous-time system (dt = 0), got dt = {s.dt}")
            lab = (tuple(getattr(s, "input_labels", ())), tuple(getattr(s, "output_labels", ())))
            if labels is None:
                labels = lab
            elif lab != labels:
                raise LPVError(f"systems[{j}]: inputs {list(lab[0])} and outputs {list(lab[1])}; expected the "
                               f"names of the first grid point's system, inputs {list(labels[0])} and outputs "
                               f"{list(labels[1])}")
        shapes = [tuple(np.shape(getattr(s, k)) for k in "ABCD") for s in systems]
        for j, sh in enumerate(shapes):
            if sh != shapes[0]:
                raise LPVError(f"systems[{j}]: A, B, C, D of shapes {list(sh)}; expected {list(shapes[0])} as at "
                               f"the first grid point (same states, inputs, outputs everywhere)")
        return cls.from_arrays(rho, *(np.stack([np.asarray(getattr(s, k), dtype=float) for s in systems])
                                      for k in "ABCD"), **kwargs)

    def summary(self) -> dict:
        return {"parameter": self.name if isinstance(self.name, str) else list(self.name), "n_parameters":
                self.n_params, "grid": self.rho.tolist(), "n_states": self.n_states,
                "n_w": self.n_w, "n_u": self.n_u, "n_z": self.n_z, "n_y": self.n_y,
                "rate_bounds": self.rate_bounds.tolist(), "n_basis": self.n_basis, "quadratic": self.quadratic}


def _basis_arrays(basis, rho: NDArray) -> tuple[NDArray, NDArray]:
    if basis is None:
        return constant_basis(rho)
    if callable(basis):
        return basis(rho)
    try:
        values, derivs = basis
    except (TypeError, ValueError):
        raise LPVError("basis: expected a function of the grid, a (values, derivatives) pair, or None") from None
    return np.asarray(values, dtype=float), np.asarray(derivs, dtype=float)


def _flatten_systems(systems: Any, rho: Any) -> tuple[list, Any]:
    """(systems as a flat list, the grid points) from a list, a nested list on a tensor grid, or a dict."""
    if isinstance(systems, Mapping):
        if rho is not None:
            raise LPVError("rho: expected None when systems is a dict keyed by grid point (the keys are the points)")
        keys = list(systems)
        try:
            pts = np.array([np.atleast_1d(np.asarray(k, dtype=float)) for k in keys])
        except (TypeError, ValueError):
            raise LPVError(f"systems: expected dict keys that are numbers or tuples of p numbers, got {keys[:3]}...") \
                from None
        order = np.lexsort(pts.T[::-1])
        pts = pts[order]
        return [systems[keys[i]] for i in order], (pts[:, 0] if pts.shape[1] == 1 else pts)
    systems = list(systems)
    if systems and isinstance(systems[0], (list, tuple)):
        try:
            axes = [np.asarray(a, dtype=float) for a in rho]
        except (TypeError, ValueError):
            axes = []
        if not axes or any(a.ndim != 1 for a in axes):
            raise LPVError(f"rho: with a nested list of systems, expected the tensor grid's axes (axis_1, ..., "
                           f"axis_p), got {rho!r}")
        flat: list = []

        def walk(level, node, where):
            if level == len(axes):
                flat.append(node)
                return
            if not isinstance(node, (list, tuple)) or len(node) != len(axes[level]):
                raise LPVError(f"systems{where}: expected a list of {len(axes[level])} (axis {level} of rho), got "
                               f"{len(node) if isinstance(node, (list, tuple)) else type(node).__name__}")
            for i, sub in enumerate(node):
                walk(level + 1, sub, f"{where}[{i}]")

        walk(0, systems, "")
        return flat, tensor_grid(*axes)
    if rho is None:
        raise LPVError("rho: expected the grid points ((N,) or (N, p)) for a list of systems")
    return systems, rho

