"""Piecewise-affine schedules in the axial load F_x: the one type for "M_e + F_x M_g on segment s".

A schedule holds named matrices (``"A"``, ``"Bd"``, ``"Lw"``, ...) over a load range split at the
``knots`` (N, strictly increasing, ``N >= 2``). Segment ``s`` spans ``[knots[s], knots[s+1]]`` and holds,
per name, an offset ``e[name][s]`` and a slope ``g[name][s]`` (per N)::

    M(F_x) = e[name][s] + F_x g[name][s],   s = segment_of(F_x)

Two knots are one affine segment: the controller of the paper (eq. 48) and the generalised plant
(eq. 28). More knots are the controller scheduled on a load grid (``docs/artifact.md``). The controller
artifact (:class:`rt_core.artifact.ControllerArtifact`), ``synthesis.verify``, ``synthesis.discretize``,
``synthesis.genplant`` and the step benchmark all evaluate their schedules through this type.

Numpy only (rt_core imports no scipy). Nothing here is real-time safe: :meth:`PiecewiseAffine.at`
allocates its results. The compiled step (``rt_core.kernel``) reads its own packed copy of the matrices
and finds the segment by the same rule (:meth:`PiecewiseAffine.segment_of`).
"""

from __future__ import annotations

import bisect
import types
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["PiecewiseAffine"]


def _checked_knots(knots: ArrayLike) -> NDArray[np.float64]:
    """The knots as a read-only float64 (N,) array; ValueError unless N >= 2, finite, strictly increasing."""
    raw = np.asarray(knots)
    if raw.dtype.kind not in "fiu":
        raise ValueError(f"knots: expected real loads in N, got dtype {raw.dtype}")
    if raw.ndim != 1 or raw.size < 2:
        raise ValueError(f"knots: expected a 1-D array of at least 2 loads in N (2: one affine segment), "
                         f"got shape {raw.shape}")
    k = np.array(raw, dtype=np.float64)
    if not np.all(np.isfinite(k)):
        raise ValueError(f"knots: expected finite loads in N, got {k.tolist()}")
    if not np.all(np.diff(k) > 0):
        i = int(np.argmin(np.diff(k) > 0))
        raise ValueError(f"knots: expected strictly increasing loads in N, got {float(k[i])!r} then "
                         f"{float(k[i + 1])!r} at index {i} of {k.tolist()}")
    k.setflags(write=False)
    return k


def _readonly(a: NDArray) -> NDArray:
    """A read-only view of ``a`` (no copy; the caller's array keeps its own flags)."""
    v = a.view()
    v.setflags(write=False)
    return v


@dataclass(frozen=True, eq=False)
class PiecewiseAffine:
    """Named matrices, each affine in F_x on every segment between consecutive knots.

    Parameters
    ----------
    knots
        Segment boundaries in N, shape ``(N,)``, finite and strictly increasing, ``N >= 2``.
    e, g
        Per name, the offsets and slopes of every segment: ``e[name]`` shape ``(S, r, c)`` with
        ``S = N - 1``, ``g[name]`` the same shape (unit of ``e`` per N). A 2-D ``(r, c)`` array is taken
        as ``(1, r, c)`` when ``S = 1``. Both mappings hold the same names; their order is ``e``'s.

    Notes
    -----
    The arrays are not copied: the schedule holds read-only float64 views of them (a float64 input
    is viewed, any other real dtype converted once). Equality compares knots, names and every array.
    The schedule is not required to be continuous at the knots; :meth:`through` builds one that is.
    """

    knots: NDArray[np.float64]
    e: Mapping[str, NDArray[np.float64]]
    g: Mapping[str, NDArray[np.float64]]
    # derived in __post_init__ for at(), called per sample by the numpy step baseline: the interior knots
    # as Python floats (bisect on a tuple is ~10x faster than np.searchsorted on 2-10 knots, same answer)
    # and each segment's 2-D views made once (indexing a 3-D array makes a new view object: ~0.2 us per
    # matrix and call)
    _inner: tuple[float, ...] = field(init=False, repr=False, compare=False)
    _e: dict[str, tuple[NDArray[np.float64], ...]] = field(init=False, repr=False, compare=False)
    _g: dict[str, tuple[NDArray[np.float64], ...]] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: the normalised fields are installed once, here
        k = _checked_knots(self.knots)
        S = k.size - 1
        if not isinstance(self.e, Mapping) or not isinstance(self.g, Mapping):
            raise TypeError(f"e, g: expected mappings name -> array, got {type(self.e).__name__}, "
                            f"{type(self.g).__name__}")
        if set(self.e) != set(self.g):
            raise ValueError(f"e, g: expected the same names, got {sorted(self.e)} and {sorted(self.g)}")
        es: dict[str, NDArray] = {}
        gs: dict[str, NDArray] = {}
        for name in self.e:
            if not isinstance(name, str):
                raise TypeError(f"e: expected str names, got {name!r}")
            pair = []
            for part, value in (("e", self.e[name]), ("g", self.g[name])):
                arr = np.asarray(value)
                if arr.dtype.kind not in "fiu":
                    raise ValueError(f"{part}[{name!r}]: expected a real matrix, got dtype {arr.dtype}")
                if arr.ndim == 2 and S == 1:
                    arr = arr[np.newaxis]
                if arr.ndim != 3 or arr.shape[0] != S:
                    raise ValueError(f"{part}[{name!r}]: expected shape ({S}, rows, cols) for {k.size} knots "
                                     f"(one matrix per segment), got {arr.shape}")
                pair.append(_readonly(arr.astype(np.float64, copy=False)))
            if pair[0].shape != pair[1].shape:
                raise ValueError(f"e[{name!r}], g[{name!r}]: expected equal shapes, got {pair[0].shape} and "
                                 f"{pair[1].shape}")
            es[name], gs[name] = pair
        set_(self, "knots", k)
        set_(self, "e", types.MappingProxyType(es))
        set_(self, "g", types.MappingProxyType(gs))
        set_(self, "_inner", tuple(float(x) for x in k[1:-1]))
        set_(self, "_e", {n: tuple(M) for n, M in es.items()})
        set_(self, "_g", {n: tuple(M) for n, M in gs.items()})

    # -- construction ----------------------------------------------------------------------
    @classmethod
    def through(cls, knots: ArrayLike, values_per_knot: Sequence[Mapping[str, ArrayLike]]) -> "PiecewiseAffine":
        """The continuous piecewise-affine schedule through given matrices at the knots.

        Segment s is the affine interpolation between knots s and s+1: slope
        ``(M[s+1] - M[s]) / (knots[s+1] - knots[s])``, offset ``M[s] - knots[s] slope``, so the schedule
        reproduces the values at the knots (to round-off) and is continuous there.

        Parameters
        ----------
        knots
            Loads in N, shape ``(N,)``, strictly increasing, ``N >= 2``.
        values_per_knot
            ``N`` mappings ``name -> matrix``, one per knot, all with the same names and shapes.

        Returns
        -------
        PiecewiseAffine
        """
        k = _checked_knots(knots)
        if len(values_per_knot) != k.size:
            raise ValueError(f"values_per_knot: expected one mapping per knot ({k.size}), got {len(values_per_knot)}")
        names = list(values_per_knot[0])
        for i, v in enumerate(values_per_knot):
            if set(v) != set(names):
                raise ValueError(f"values_per_knot[{i}]: expected the names {sorted(names)} of knot 0, got {sorted(v)}")
        dk = np.diff(k)[:, None, None]
        e, g = {}, {}
        for name in names:
            try:
                V = np.stack([np.asarray(v[name], dtype=np.float64) for v in values_per_knot])
            except ValueError as exc:
                raise ValueError(f"values_per_knot[...][{name!r}]: expected one matrix shape at every knot, "
                                 f"got {[np.shape(v[name]) for v in values_per_knot]}") from exc
            if V.ndim != 3:
                raise ValueError(f"values_per_knot[...][{name!r}]: expected 2-D matrices, got shape {V.shape[1:]}")
            G = (V[1:] - V[:-1]) / dk
            e[name], g[name] = V[:-1] - k[:-1, None, None] * G, G
        return cls(knots=k, e=e, g=g)

    @classmethod
    def affine(cls, F0: float, M0: Mapping[str, ArrayLike], F1: float, M1: Mapping[str, ArrayLike]
               ) -> "PiecewiseAffine":
        """One affine segment with ``M(F0) = M0`` and ``M(F1) = M1`` (loads in N, ``F0 < F1``).

        Slope ``(M1 - M0) / (F1 - F0)``, offset ``M0 - F0 slope``: :meth:`through` with two knots.
        """
        return cls.through([F0, F1], [M0, M1])

    def select(self, names: Iterable[str]) -> "PiecewiseAffine":
        """The schedule of ``names`` only, in that order (the arrays are shared, not copied)."""
        names = self._names(names)
        return PiecewiseAffine(knots=self.knots, e={n: self.e[n] for n in names}, g={n: self.g[n] for n in names})

    # -- shape ---------------------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """The names of the matrices, in order."""
        return tuple(self.e)

    @property
    def n_segments(self) -> int:
        """Number of affine segments ``S = len(knots) - 1``."""
        return int(self.knots.size - 1)

    # -- evaluation ------------------------------------------------------------------------------
    def segment_of(self, F: float) -> int:
        """Index of the segment holding the load F (N).

        Clamped: below the first knot is segment 0, above the last is ``S - 1``. At an interior knot the
        segment to its right (``np.searchsorted(knots[1:-1], F, side="right")``); NaN gives ``S - 1``
        (numpy sorts NaN last). The compiled step uses the same rule.
        """
        # bisect_right is np.searchsorted(..., side="right"), NaN included (every comparison with it is false)
        return bisect.bisect_right(self._inner, float(F))

    def at(self, F: float, names: Iterable[str] | str | None = None, *, segment: int | None = None
           ) -> tuple[NDArray[np.float64], ...]:
        """The matrices ``e[name][s] + F g[name][s]`` at load F (N), new arrays.

        Parameters
        ----------
        F
            Load in N. Not clamped: outside the knots the end segment's affine map is extrapolated.
        names
            Which matrices, in this order (a single name is one); default all, in :attr:`names` order.
        segment
            Evaluate this segment's affine map instead of F's own (e.g. a knot's left-hand value).

        Returns
        -------
        tuple of ndarray
            One matrix per name.
        """
        f = float(F)
        s = bisect.bisect_right(self._inner, f) if segment is None else self._segment_index(segment)
        e, g = self._e, self._g
        try:
            return tuple([e[n][s] + f * g[n][s] for n in (self._names(names) if names is not None else e)])
        except KeyError as exc:
            raise KeyError(f"unknown matrix {exc.args[0]!r}; expected one of {self.names}") from None

    def segment(self, s: int, names: Iterable[str] | str | None = None) -> tuple[NDArray[np.float64], ...]:
        """The 2-D offsets and slopes of segment ``s``: ``(e[n0][s], g[n0][s], e[n1][s], g[n1][s], ...)``.

        Read-only views (no copy). ``names`` as in :meth:`at`.
        """
        s = self._segment_index(s)
        out: list[NDArray] = []
        for n in (self._names(names) if names is not None else self.e):
            if n not in self.e:
                raise KeyError(f"unknown matrix {n!r}; expected one of {self.names}")
            out += (self.e[n][s], self.g[n][s])
        return tuple(out)

    # -- helpers --------------------------------------------------------------------------------
    def _segment_index(self, s: int) -> int:
        if isinstance(s, bool) or not isinstance(s, (int, np.integer)) or not 0 <= s < self.n_segments:
            raise IndexError(f"segment: expected an integer in [0, {self.n_segments - 1}], got {s!r}")
        return int(s)

    @staticmethod
    def _names(names: Iterable[str] | str) -> tuple[str, ...]:
        return (names,) if isinstance(names, str) else tuple(names)

    def __eq__(self, other: object) -> bool:
        """Equal when the knots, the names (in order) and every offset and slope are equal."""
        if not isinstance(other, PiecewiseAffine):
            return NotImplemented
        return (np.array_equal(self.knots, other.knots) and self.names == other.names
                and all(np.array_equal(self.e[n], other.e[n]) and np.array_equal(self.g[n], other.g[n])
                        for n in self.names))

    __hash__ = None  # type: ignore[assignment]  # holds arrays: not hashable

    def __reduce__(self):
        # the mapping proxies do not pickle; rebuild from plain dicts (the arrays come back as copies)
        return (PiecewiseAffine, (self.knots, dict(self.e), dict(self.g)))

    def __repr__(self) -> str:
        shapes = ", ".join(f"{n}: {self.e[n].shape[1:]}" for n in self.names)
        return (f"PiecewiseAffine({self.n_segments} segment{'s' if self.n_segments != 1 else ''} on "
                f"[{self.knots[0]:g}, {self.knots[-1]:g}] N; {shapes})")

