"""A gridded linear parameter-varying (LPV) system: state-space data on a grid of the parameter rho.

    x' = A(rho) x + B(rho) [w; u],   [z; y] = C(rho) x + D(rho) [w; u]

with the controls ``u`` the last ``n_u`` inputs and the measurements ``y`` the last ``n_y``
outputs (the convention of LPVTools' ``lpvsyn(P, nmeas, ncon)`` and of python-control's
``hinfsyn``). The parameter's rate is bounded, ``rate_bounds[0] <= d rho/dt <= rate_bounds[1]``,
and the parameter-dependent Lyapunov matrices of the synthesis and analysis LMIs are
``X(rho) = sum_k basis[i, k] X_k`` at grid point i, with ``d X/dt = rho_dot sum_k
basis_deriv[i, k] X_k``. A constant basis (one function, derivative 0) is quadratic stability:
the rate bound does not enter.

One parameter today; the arrays keep the parameter axis last where a second one would go
(``rho`` (N,), ``basis_deriv`` (N, k)), so that a multi-parameter grid can extend them to
(N, n_rho) and (N, k, n_rho) without changing the state-space arrays.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any, Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from synthesis.genplant import Vertex

__all__ = ["GriddedLPV", "LPVError", "constant_basis", "affine_basis", "trig_basis", "diagonal_scaling"]


class LPVError(ValueError):
    """A gridded LPV system (or its file) that is not what the functions accept; the message says what is."""


def constant_basis(rho: NDArray) -> tuple[NDArray, NDArray]:
    """Basis {1}: one Lyapunov matrix for all rho (quadratic stability; the rate bound is ignored)."""
    n = len(rho)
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


def _array(name: str, value: Any, ndim: int) -> NDArray[np.float64]:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise LPVError(f"{name}: expected a real array, got {type(value).__name__} ({exc})") from None
    if arr.ndim != ndim:
        raise LPVError(f"{name}: expected {ndim} dimensions, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        idx = tuple(int(i) for i in np.argwhere(~np.isfinite(arr))[0])
        raise LPVError(f"{name}: expected finite numbers, got {arr[idx]} at index {idx}")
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
        (N,) strictly increasing grid of the scheduling parameter (its own unit, e.g. rad or N).
    A, B, C, D
        (N, n, n), (N, n, m), (N, p, n), (N, p, m): the system at each grid point.
    n_u, n_y
        Number of controls (the last ``n_u`` inputs) and of measurements (the last ``n_y`` outputs),
        each at least 1 and fewer than the inputs / outputs (a plant, not a closed loop: ``lpvnorm``
        closes it with a controller).
    rate_bounds
        (2,) ``[lower, upper]`` bound on d rho/dt (unit of rho per s); lower <= 0 <= upper.
    basis, basis_deriv
        (N, k): values and d/drho of the k basis functions of the Lyapunov matrices at each point.
    name
        The parameter's name, for reports (``"rho"``, ``"F_x"``).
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
        set_(self, "rho", _array("rho", self.rho, 1))
        for key in "ABCD":
            set_(self, key, _array(key, getattr(self, key), 3))
        set_(self, "rate_bounds", _array("rate_bounds", self.rate_bounds, 1))
        set_(self, "basis", _array("basis", self.basis, 2))
        set_(self, "basis_deriv", _array("basis_deriv", self.basis_deriv, 2))
        N = len(self.rho)
        if N < 1:
            raise LPVError("rho: expected at least one grid point, got none")
        if N > 1 and not np.all(np.diff(self.rho) > 0):
            raise LPVError(f"rho: expected strictly increasing grid points, got {self.rho.tolist()}")
        n = self.A.shape[1]
        if self.A.shape != (N, n, n):
            raise LPVError(f"A: expected shape (N, n, n) = ({N}, n, n) for {N} grid points, got {self.A.shape}")
        if n < 1:
            raise LPVError("A: expected at least one state, got n = 0")
        m, p = self.B.shape[2], self.C.shape[1]
        for key, shape in (("B", (N, n, m)), ("C", (N, p, n)), ("D", (N, p, m))):
            if getattr(self, key).shape != shape:
                raise LPVError(f"{key}: expected shape {shape} (N grid points, n = {n} states, m = {m} inputs, "
                               f"p = {p} outputs), got {getattr(self, key).shape}")
        set_(self, "n_u", _count("n_u", self.n_u, m))
        set_(self, "n_y", _count("n_y", self.n_y, p))
        if self.n_u >= m:
            raise LPVError(f"n_u: expected fewer controls than inputs ({m}): at least one exogenous input w, "
                           f"got n_u = {self.n_u}")
        if self.n_y >= p:
            raise LPVError(f"n_y: expected fewer measurements than outputs ({p}): at least one performance "
                           f"output z, got n_y = {self.n_y}")
        if self.rate_bounds.shape != (2,) or not self.rate_bounds[0] <= 0 <= self.rate_bounds[1]:
            raise LPVError(f"rate_bounds: expected [lower, upper] with lower <= 0 <= upper (d{self.name}/dt), "
                           f"got {self.rate_bounds.tolist()}")
        k = self.basis.shape[1] if self.basis.ndim == 2 else 0
        for key in ("basis", "basis_deriv"):
            if getattr(self, key).shape != (N, k) or k < 1:
                raise LPVError(f"{key}: expected shape (N, k) = ({N}, k >= 1), got {getattr(self, key).shape} "
                               f"(basis has {self.basis.shape})")
        if not np.all(np.abs(self.basis).max(axis=1) > 0):
            i = int(np.argmin(np.abs(self.basis).max(axis=1)))
            raise LPVError(f"basis: every grid point needs a non-zero basis function, all are 0 at "
                           f"{self.name} = {self.rho[i]}")
        if not isinstance(self.name, str) or not self.name:
            raise LPVError(f"name: expected a non-empty string, got {self.name!r}")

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
    def quadratic(self) -> bool:
        """True when every basis derivative is 0: the Lyapunov matrix cannot change with rho(t)."""
        return not np.any(self.basis_deriv)

    @property
    def rates(self) -> tuple[float, ...]:
        """The rates at which the LMIs are imposed: both bounds (the LMIs are affine in d rho/dt), one if equal."""
        lo, hi = (float(r) for r in self.rate_bounds)
        return (0.0,) if self.quadratic else ((lo,) if lo == hi else (lo, hi))

    def partition(self, i: int) -> Vertex:
        """The generalised plant at grid point i split into (w, u; z, y); D22 must be 0 (raises otherwise)."""
        nw, nz = self.n_w, self.n_z
        B, C, D = self.B[i], self.C[i], self.D[i]
        D22 = D[nz:, nw:]
        if np.any(D22):
            raise LPVError(f"D22 (measurements from controls) must be 0 for lpvsyn, got max |D22| = "
                           f"{np.abs(D22).max():.3g} at {self.name} = {self.rho[i]:g}; absorb it into the "
                           f"controller (u -> y feedthrough loop transformation) first")
        return Vertex(A=np.array(self.A[i]), B1=np.array(B[:, :nw]), B2=np.array(B[:, nw:]),
                      C1=np.array(C[:nz]), C2=np.array(C[nz:]), D11=np.array(D[:nz, :nw]),
                      D12=np.array(D[:nz, nw:]), D21=np.array(D[nz:, :nw]))

    def partitions(self) -> list[Vertex]:
        return [self.partition(i) for i in range(self.n_points)]

    # --- variants ---
    def with_basis(self, basis: NDArray, basis_deriv: NDArray) -> "GriddedLPV":
        return replace(self, basis=basis, basis_deriv=basis_deriv)

    def with_rate_bounds(self, lower: float, upper: float) -> "GriddedLPV":
        return replace(self, rate_bounds=np.array([lower, upper], dtype=float))

    def quadratic_variant(self) -> "GriddedLPV":
        """The same plant with the constant basis: the arbitrary-rate (quadratic) problem."""
        return replace(self, basis=np.ones((self.n_points, 1)), basis_deriv=np.zeros((self.n_points, 1)))

    def frozen(self, i: int):
        """The system at grid point i as a python-control ``StateSpace``."""
        import control

        return control.ss(self.A[i], self.B[i], self.C[i], self.D[i])

    # --- constructors ---
    @classmethod
    def from_arrays(cls, rho, A, B, C, D, *, n_u: int, n_y: int, rate_bounds=(0.0, 0.0),
                    basis: Callable[[NDArray], tuple[NDArray, NDArray]] | tuple | None = None,
                    name: str = "rho") -> "GriddedLPV":
        """From stacked arrays; ``basis`` a function of the grid (e.g. :func:`trig_basis`), a
        ``(values, derivatives)`` pair of (N, k) arrays, or None for the constant basis."""
        rho = np.asarray(rho, dtype=float)
        values, derivs = _basis_arrays(basis, rho)
        return cls(rho=rho, A=A, B=B, C=C, D=D, n_u=n_u, n_y=n_y, rate_bounds=np.asarray(rate_bounds, dtype=float),
                   basis=values, basis_deriv=derivs, name=name)

    @classmethod
    def from_function(cls, f: Callable[[float], Sequence[NDArray]], rho, **kwargs) -> "GriddedLPV":
        """``f(rho) -> (A, B, C, D)`` evaluated at every grid point; keyword arguments as :meth:`from_arrays`."""
        rho = np.asarray(rho, dtype=float)
        mats = [tuple(np.asarray(M, dtype=float) for M in f(float(r))) for r in rho]
        for r, m in zip(rho, mats):
            if len(m) != 4:
                raise LPVError(f"f({r:g}) returned {len(m)} matrices; expected (A, B, C, D)")
            if any(M.shape != M0.shape for M, M0 in zip(m, mats[0])):
                raise LPVError(f"f({r:g}) returned shapes {[M.shape for M in m]}, expected "
                               f"{[M.shape for M in mats[0]]} as at the first grid point")
        return cls.from_arrays(rho, *(np.stack([m[j] for m in mats]) for j in range(4)), **kwargs)

    @classmethod
    def from_statespace(cls, systems: Sequence[Any], rho, **kwargs) -> "GriddedLPV":
        """From python-control ``StateSpace`` objects, one per grid point (continuous time, same sizes)."""
        systems = list(systems)
        if len(systems) != len(np.atleast_1d(rho)):
            raise LPVError(f"expected one StateSpace per grid point ({len(np.atleast_1d(rho))}), got {len(systems)}")
        for j, s in enumerate(systems):
            if not all(hasattr(s, k) for k in "ABCD"):
                raise LPVError(f"systems[{j}]: expected a python-control StateSpace, got {type(s).__name__}")
            if getattr(s, "dt", 0) not in (0, None):
                raise LPVError(f"systems[{j}]: expected a continuous-time system (dt = 0), got dt = {s.dt}")
        return cls.from_arrays(rho, *(np.stack([np.asarray(getattr(s, k), dtype=float) for s in systems])
                                      for k in "ABCD"), **kwargs)

    def summary(self) -> dict:
        return {"parameter": self.name, "grid": self.rho.tolist(), "n_states": self.n_states,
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


