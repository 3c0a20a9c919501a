"""The controller artifact: one ``.npz`` file holding a gain-scheduled controller.

This module owns the artifact format (``docs/artifact.md``). Synthesis writes
artifacts through :meth:`ControllerArtifact.save`; the runtime reads them
through :meth:`ControllerArtifact.load`. Both go through the same validation
(:meth:`ControllerArtifact.__post_init__`), so an artifact that loads is one the
runtime can step. A file is untrusted input (the rig daemon loads what people drop
into a folder): :meth:`ControllerArtifact.load` also holds it to an
:class:`ArtifactLimits` (file and unpacked size, state count, entry magnitude, sample
time, output limit, spectral radius), checking the sizes from the zip directory and
the ``.npy`` headers before it decompresses anything.

The controller is affine in the measured axial load F_x (eq. 47, 48 of the
paper)::

    A_c(F_x) = A_e + F_x A_g,   B_c(F_x) = B_e + F_x B_g,   ...   u = K(F_x) y

and so is its discrete (sample time ``Ts``) counterpart ``Ad_e + F_x Ad_g`` etc. A
*segmented* artifact (format 2) is piecewise affine instead: the load range is split at the
knots ``F_x_knots`` (N, increasing, from F_x_min to F_x_max) and segment ``s`` holds its own
``A_e[s], A_g[s], ...`` (3-D arrays, one 2-D matrix per segment), continuous at the knots.
That is the form of a controller scheduled on a load grid (the rate-bounded synthesis of
``synthesis.gainsched``); one segment is the affine controller of the paper. Every evaluation
``M_e[s] + F_x M_g[s]`` goes through the artifact's :attr:`ControllerArtifact.schedule`, a
:class:`rt_core.schedule.PiecewiseAffine` over the file's arrays (no copy).
Inputs y are the strain-amplifier voltages [y_y, y_z] in V, outputs u the
real-time outputs [u_y, u_z] in V, F_x in N.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import pathlib
import struct
import tempfile
import zipfile
import zlib
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from rt_core.schedule import PiecewiseAffine

if TYPE_CHECKING:  # annotations only: rt_core never imports python-control at import time
    import control

__all__ = [
    "FORMAT_VERSION",
    "SUPPORTED_FORMAT_VERSIONS",
    "ArtifactError",
    "ArtifactLimits", "spectral_radius_bound", "read_npz_bounded",
    "ControllerArtifact",
    "DEFAULT_LIMITS",
    "MATRIX_KEYS",
    "CONTINUOUS_KEYS",
    "DISCRETE_KEYS",
    "SCALAR_KEYS",
    "OPTIONAL_KEYS",
    "CONTINUOUS_NAMES", "DISCRETE_NAMES", "ANTI_WINDUP_NAME",
    "artifact_sha256",
    "random_artifact",
    "schedule_through",
]

#: Version of the artifact layout written; bumped on any incompatible change of keys or meaning.
#: 2 added the optional ``F_x_knots`` and 3-D (segmented) matrices.
FORMAT_VERSION = 2
#: Versions this module reads: 1 files are affine (one segment) and load unchanged.
SUPPORTED_FORMAT_VERSIONS = (1, 2)

CONTINUOUS_KEYS = ("A_e", "A_g", "B_e", "B_g", "C_e", "C_g", "D_e", "D_g")
DISCRETE_KEYS = ("Ad_e", "Ad_g", "Bd_e", "Bd_g", "Cd_e", "Cd_g", "Dd_e", "Dd_g")
MATRIX_KEYS = CONTINUOUS_KEYS + DISCRETE_KEYS
SCALAR_KEYS = ("Ts", "F_x_min", "F_x_max", "gamma")
OPTIONAL_KEYS = ("Lw_e", "Lw_g")
#: Names of the matrices in :attr:`ControllerArtifact.schedule`: key ``<name>_e`` / ``<name>_g``.
CONTINUOUS_NAMES = ("A", "B", "C", "D")
DISCRETE_NAMES = ("Ad", "Bd", "Cd", "Dd")
ANTI_WINDUP_NAME = "Lw"
KNOTS_KEY = "F_x_knots"
_META_KEY = "meta"
_ALL_KEYS = frozenset(MATRIX_KEYS + SCALAR_KEYS + OPTIONAL_KEYS + (KNOTS_KEY, _META_KEY))
#: Continuity at a knot: the two segments' values agree to this, relative to the matrix's largest entry.
KNOT_CONTINUITY_RTOL = 1e-9
#: Zip members of a valid file: one ``<key>.npy`` per key, so never more than there are keys.
MAX_MEMBERS = len(_ALL_KEYS)
#: Largest zip central directory read, bytes: 1 KiB per member (the shipped files' are 1.3 KB in all,
#: 46 bytes plus a name of at most 13 per member). Checked from the end record before ``zipfile`` parses
#: the directory, which it does whole: 700 000 empty entries in a 57 MiB file took 440 MiB and 5 s.
_MAX_CENTRAL_DIRECTORY_BYTES = 1024 * MAX_MEMBERS
#: Compression methods read: the two ``np.savez`` / ``np.savez_compressed`` write. bzip2 and LZMA are
#: refused because ``zipfile`` decompresses them without an output bound per read (a bomb's vector).
_ZIP_METHODS = {zipfile.ZIP_STORED: "stored", zipfile.ZIP_DEFLATED: "deflated"}
#: Largest ``.npy`` header read, bytes (numpy's own default ``max_header_size``; ours are < 200 bytes).
_NPY_MAX_HEADER_BYTES = 10_000
#: Bytes decompressed per read of a member.
_READ_CHUNK_BYTES = 1 << 18  # 256 KiB: each copy holds the GIL (page faults included): ~2 ms at most here
_MIB = 1 << 20


class ArtifactError(ValueError):
    """A controller artifact is malformed: missing key, wrong shape, non-finite value, bad version, corrupt file,
    or outside the :class:`ArtifactLimits` it was loaded with."""


#: squarings of :func:`spectral_radius_bound`: the bound is ``||M^(2^m)||_F^(1/2^m)``
SPECTRAL_SQUARINGS = 10


def spectral_radius_bound(M: NDArray[np.float64], squarings: int = SPECTRAL_SQUARINGS) -> float:
    """An upper bound on the spectral radius of ``M``: ``||M^k||_F^(1/k)`` with ``k = 2^squarings``.

    Any submultiplicative norm gives ``rho(M) <= ||M^k||^(1/k)``, and the right side tends to
    ``rho(M)`` as k grows: with k = 1024 it exceeds rho by the factor ``(sqrt(n) kappa)^(1/k)``
    (n the size, kappa the eigenvector condition number): 1.3 % for n = 256 and kappa = 1e4.
    Computed by repeated squaring with normalisation (no overflow), in matrix products: BLAS
    releases the GIL, so other threads of the process (the rig's e-stop) keep running. NaN or inf
    in ``M`` gives NaN (refused by a ``not rho <= bound`` check).
    """
    B = np.array(M, dtype=np.float64)
    if not np.all(np.isfinite(B)):
        return math.nan
    log_c = 0.0
    nrm = float(np.linalg.norm(B))
    for j in range(squarings + 1):
        if nrm == 0.0:
            return 0.0  # nilpotent: some power is zero
        B /= nrm
        log_c += math.log(nrm) / 2.0 ** j  # log of ||M^(2^j)||^(1/2^j), accumulated scale by scale
        if j == squarings:
            break
        B = B @ B
        nrm = float(np.linalg.norm(B))
    return math.exp(log_c)


@dataclass(frozen=True)
class ArtifactLimits:
    """Bounds a controller file must keep to be loaded (:meth:`ControllerArtifact.load`).

    An artifact file is untrusted input: the rig daemon loads whatever is dropped into its folder.
    These bounds keep a load's memory and time small and refuse a controller that cannot be meant
    for a beam rig, before anything reaches the real-time step. The defaults carry a wide margin over
    everything this project ships or builds (measured values in docs/artifact.md, "Limits"); a rig
    narrows them from its configuration (``dataclasses.replace(DEFAULT_LIMITS, ...)``). Every bound
    is inclusive. A float bound of ``math.inf`` switches that check off (NaN is still refused).

    Attributes
    ----------
    max_file_bytes
        Size of the file on disk, bytes (default 64 MiB; the shipped files are 0.25 and 0.71 MB).
        Checked with ``os.fstat`` before the file is read, and the read is capped.
    max_unpacked_bytes
        Sum of the arrays' sizes once decompressed, bytes (default 64 MiB), as declared by the zip
        directory and by the ``.npy`` headers, each checked before any member is decompressed; the
        decompression of each member is capped at its declared size as well.
    max_states
        Controller states n (default 256; the shipped controllers have 36 and 34, the benchmarks'
        random one 44), on every state axis of every matrix. Read from the ``.npy`` headers, before
        the arrays. A 256-state step measured 19 us (p50) from Python, a tenth of the 200 us sample;
        whether a controller is fast enough for a rig is the daemon's own timing check.
    max_segments
        Affine segments of a scheduled artifact (default 64; the default controller has 9), from the
        headers too. The step finds its segment by a linear scan of the knots every sample.
    max_entry_abs
        Bound on ``|entry|`` of every matrix, and of every scheduled matrix ``M_e + F_x M_g`` at every
        knot (default 1e9). The largest entry shipped or built by the tests is 8.6e4 (the default
        controller's continuous ``A_e``; its discrete matrices stay below 400); a continuous mode at
        the 2.5 kHz Nyquist frequency has ``omega**2 = 2.5e8``. A sum of the step's products is then
        at most (number of terms) x 1e9 x the largest |x|, |y|: the 1.8e308 of float64 is out of reach
        for any physical state, and a state that has grown for many samples is held by the step's
        finiteness check (``NONFINITE_STATE``).
    Ts_range_s
        ``(min, max)`` sample time, s (default 1 us to 1 s; the paper's and the shipped 200 us). One
        step takes microseconds, so no loop keeps up with less than 1 us; a controller of a beam whose
        first mode is near 190 Hz (docs/model.md) cannot sample at 1 s. Both ends refuse unit mix-ups
        (3600 for an hour, 1e-12).
    max_u_limit_V
        Largest ``meta["u_limit_V"]``, V (default 1000 V; piezo stacks take at most a few hundred
        volts; the shipped controllers say 2.5 V). An explicit ``u_limit_V`` given to
        :class:`~rt_core.controller.Controller` is the caller's and is not bounded here.
    max_spectral_radius
        Largest spectral radius per sample of ``Ad(F_x)``, and of ``Ad(F_x) - Lw(F_x) Cd(F_x)`` when the
        artifact has anti-windup (the saturated loop), at every knot (default 1.5). The shipped default
        controller is unstable on its own on purpose (1.027: a continuous pole at up to +136 rad/s,
        sampled at 200 us; the quadratic one 1.068; with anti-windup both are below 1); 1.5 multiplies
        the state by 1.5 every sample, a factor 4e17 in 100 samples. A plausibility bound, not a
        stability certificate (that is ``beamctl verify``).
    """

    max_file_bytes: int = 64 * _MIB
    max_unpacked_bytes: int = 64 * _MIB
    max_states: int = 256
    max_segments: int = 64
    max_entry_abs: float = 1e9
    Ts_range_s: tuple[float, float] = (1e-6, 1.0)
    max_u_limit_V: float = 1000.0
    max_spectral_radius: float = 1.5

    def __post_init__(self) -> None:
        for name in ("max_file_bytes", "max_unpacked_bytes", "max_states", "max_segments"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not v >= 1:
                raise ValueError(f"ArtifactLimits.{name}: expected an integer >= 1, got {v!r}")
            object.__setattr__(self, name, int(v))
        for name in ("max_entry_abs", "max_u_limit_V", "max_spectral_radius"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not v > 0:
                raise ValueError(f"ArtifactLimits.{name}: expected a number > 0 (inf: no bound), got {v!r}")
            object.__setattr__(self, name, float(v))
        r = self.Ts_range_s
        try:
            lo, hi = (float(t) for t in r)
        except (TypeError, ValueError):
            raise ValueError(f"ArtifactLimits.Ts_range_s: expected (min, max) in s, got {r!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
            raise ValueError(f"ArtifactLimits.Ts_range_s: expected finite 0 < min <= max in s, got {r!r}")
        object.__setattr__(self, "Ts_range_s", (lo, hi))


#: The limits :meth:`ControllerArtifact.load` applies unless given others.
DEFAULT_LIMITS = ArtifactLimits()


def artifact_sha256(path: str | os.PathLike[str]) -> str:
    """Return the SHA-256 hex digest of an artifact file's bytes.

    Parameters
    ----------
    path
        File to hash.

    Returns
    -------
    str
        64 lowercase hex digits.
    """
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _as_matrix(name: str, value: Any) -> NDArray[np.float64]:
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiu":
        raise ArtifactError(f"{name}: expected a real floating-point matrix, got dtype {arr.dtype}")
    if arr.ndim not in (2, 3):
        raise ArtifactError(f"{name}: expected a 2-D matrix (or 3-D: one matrix per segment), got shape {arr.shape}")
    arr = np.array(arr, dtype=np.float64, order="C", copy=True)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise ArtifactError(f"{name}: expected all entries finite, got {arr[tuple(bad)]} at index {tuple(int(i) for i in bad)}")
    arr.setflags(write=False)
    return arr


def _first_outside(arr: NDArray, bound: float) -> tuple[int, ...] | None:
    """Index of the first entry that is not finite or not ``|entry| <= bound`` (NaN compares false), else None."""
    with np.errstate(invalid="ignore", over="ignore"):
        ok = np.isfinite(arr) & (np.abs(arr) <= bound)  # inf <= inf: a bound of inf must still refuse inf
    if np.all(ok):
        return None
    return tuple(int(i) for i in np.argwhere(~ok)[0])


def _check_entries(name: str, arr: NDArray, bound: float, what: str = "") -> None:
    """Refuse a non-finite entry, or one above ``bound`` in magnitude (:attr:`ArtifactLimits.max_entry_abs`)."""
    idx = _first_outside(arr, bound)
    if idx is None:
        return
    v = float(np.asarray(arr)[idx])
    if not math.isfinite(v):
        raise ArtifactError(f"{name}{what}: expected all entries finite, got {v} at index {idx}")
    raise ArtifactError(f"{name}{what} has an entry of {v:.6g} at index {idx}; expected |entry| <= {bound:g} "
                        f"(ArtifactLimits.max_entry_abs)")


def _as_scalar(name: str, value: Any) -> float:
    arr = np.asarray(value)
    if arr.size != 1 or arr.dtype.kind not in "fiu":
        raise ArtifactError(f"{name}: expected a real scalar, got dtype {arr.dtype} shape {arr.shape}")
    v = float(arr.reshape(()))
    if not math.isfinite(v):
        raise ArtifactError(f"{name}: expected a finite number, got {v}")
    return v


@dataclass(frozen=True, eq=False)
class ControllerArtifact:
    """A gain-scheduled controller, continuous and discrete, affine in F_x.

    Matrices are stored read-only as C-contiguous float64 arrays.

    Attributes
    ----------
    A_e, A_g, B_e, B_g, C_e, C_g, D_e, D_g
        Continuous controller (eq. 48): ``A_c(F_x) = A_e + F_x A_g`` etc.
        Shapes ``A (n, n)``, ``B (n, n_y)``, ``C (n_u, n)``, ``D (n_u, n_y)``.
    Ad_e, Ad_g, Bd_e, Bd_g, Cd_e, Cd_g, Dd_e, Dd_g
        Discrete controller at sample time ``Ts``, same shapes, same affine form.
    Ts
        Sample time in s (paper: 1/5000 s).
    F_x_min, F_x_max
        Design range of the axial load in N (paper: 337 N and 5000 N).
    gamma
        Achieved H-infinity performance level (dimensionless, > 0).
    meta
        JSON-serialisable dict. Stored as a JSON string under the key ``"meta"``.
        Always holds ``"format_version"`` (filled in on construction when
        absent; required in a file). May hold ``"u_limit_V"`` (the real-time
        output limit in V, > 0), weights, parameters, solver, status, timings.
    Lw_e, Lw_g
        Optional anti-windup gain, shape ``(n, n_u)``, affine in F_x:
        ``Lw(F_x) = Lw_e + F_x Lw_g``. Both or neither; ``None`` means zero.
    F_x_knots
        Segmented artifacts only: the knots in N, shape ``(n_segments + 1,)``, strictly
        increasing from ``F_x_min`` to ``F_x_max``; every matrix above is then 3-D with
        ``n_segments`` matrices, segment ``s`` valid on ``[F_x_knots[s], F_x_knots[s+1]]``.
        ``None`` for an affine artifact (one segment, 2-D matrices).
    sha256
        SHA-256 of the file this artifact was loaded from, ``None`` when built in
        memory. Not part of equality.
    """

    A_e: NDArray[np.float64]
    A_g: NDArray[np.float64]
    B_e: NDArray[np.float64]
    B_g: NDArray[np.float64]
    C_e: NDArray[np.float64]
    C_g: NDArray[np.float64]
    D_e: NDArray[np.float64]
    D_g: NDArray[np.float64]
    Ad_e: NDArray[np.float64]
    Ad_g: NDArray[np.float64]
    Bd_e: NDArray[np.float64]
    Bd_g: NDArray[np.float64]
    Cd_e: NDArray[np.float64]
    Cd_g: NDArray[np.float64]
    Dd_e: NDArray[np.float64]
    Dd_g: NDArray[np.float64]
    Ts: float
    F_x_min: float
    F_x_max: float
    gamma: float
    meta: dict = field(default_factory=dict)
    Lw_e: NDArray[np.float64] | None = None
    Lw_g: NDArray[np.float64] | None = None
    F_x_knots: NDArray[np.float64] | None = None
    sha256: str | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__  # frozen: normalised copies are installed once, here
        for name in MATRIX_KEYS:
            set_(self, name, _as_matrix(name, getattr(self, name)))
        for name in SCALAR_KEYS:
            set_(self, name, _as_scalar(name, getattr(self, name)))
        if (self.Lw_e is None) != (self.Lw_g is None):
            raise ArtifactError(
                f"Lw_e/Lw_g: expected both or neither, got Lw_e={'set' if self.Lw_e is not None else 'None'}, "
                f"Lw_g={'set' if self.Lw_g is not None else 'None'}"
            )
        if self.Lw_e is not None:
            set_(self, "Lw_e", _as_matrix("Lw_e", self.Lw_e))
            set_(self, "Lw_g", _as_matrix("Lw_g", self.Lw_g))
        self._check_shapes()
        # before the knots: the knots of an affine artifact are [F_x_min, F_x_max]
        if not 0 < self.F_x_min < self.F_x_max:
            raise ArtifactError(
                f"F_x_min, F_x_max: expected 0 < F_x_min < F_x_max, got F_x_min={self.F_x_min} N, F_x_max={self.F_x_max} N"
            )
        self._check_knots()
        self._set_schedule()
        self._check_continuity()
        self._check_schedule_finite()
        if not self.Ts > 0:
            raise ArtifactError(f"Ts: expected > 0 s, got {self.Ts}")
        if not self.gamma > 0:
            raise ArtifactError(f"gamma: expected > 0, got {self.gamma}")
        set_(self, "meta", self._check_meta(self.meta))
        if self.F_x_knots is not None and self.meta["format_version"] == 1:
            raise ArtifactError(f"meta['format_version']: 1 has no '{KNOTS_KEY}' (segmented artifacts are format 2)")

    def _check_shapes(self) -> None:
        seg = self.A_e.shape[:-2]  # () for affine, (n_segments,) for segmented
        n = self.A_e.shape[-1]
        n_y = self.B_e.shape[-1]
        n_u = self.C_e.shape[-2]
        if n < 1 or n_y < 1 or n_u < 1:
            raise ArtifactError(f"dimensions: expected n_states, n_y, n_u >= 1, got {n}, {n_y}, {n_u}")
        if seg and seg[0] < 1:
            raise ArtifactError(f"A_e: expected at least one segment, got shape {self.A_e.shape}")
        expected = {"A": (n, n), "B": (n, n_y), "C": (n_u, n), "D": (n_u, n_y)}
        names = MATRIX_KEYS + (OPTIONAL_KEYS if self.Lw_e is not None else ())
        for name in names:
            want = seg + (expected[name[0]] if name[0] != "L" else (n, n_u))
            got = getattr(self, name).shape
            if got != want:
                what = f"{seg[0]} segments, " if seg else ""
                raise ArtifactError(
                    f"{name}: expected shape {want} ({what}n_states={n}, n_y={n_y}, n_u={n_u} from A_e, B_e, C_e), "
                    f"got {got}"
                )

    def _check_knots(self) -> None:
        set_ = object.__setattr__
        segmented = self.A_e.ndim == 3
        if self.F_x_knots is None:
            if segmented:
                raise ArtifactError(f"F_x_knots: expected {self.A_e.shape[0] + 1} knots for 3-D (segmented) "
                                    f"matrices, got none")
            return
        raw = np.asarray(self.F_x_knots)
        if raw.dtype.kind not in "fiu":
            raise ArtifactError(f"F_x_knots: expected real loads in N, got dtype {raw.dtype}")
        k = np.array(raw, dtype=np.float64).reshape(-1) if raw.ndim <= 1 else None
        if k is None or not segmented or k.size != self.A_e.shape[0] + 1:
            want = f"{self.A_e.shape[0] + 1} knots" if segmented else "no knots with 2-D (affine) matrices"
            raise ArtifactError(f"F_x_knots: expected {want}, got shape {np.asarray(self.F_x_knots).shape}")
        if not (np.all(np.isfinite(k)) and np.all(np.diff(k) > 0)):
            raise ArtifactError(f"F_x_knots: expected finite, strictly increasing loads in N, got {k.tolist()}")
        if k[0] != self.F_x_min or k[-1] != self.F_x_max:
            raise ArtifactError(f"F_x_knots: expected to run from F_x_min = {self.F_x_min} N to F_x_max = "
                                f"{self.F_x_max} N, got {k[0]} ... {k[-1]} N")
        k.setflags(write=False)
        set_(self, "F_x_knots", k)

    def _set_schedule(self) -> None:
        # not a dataclass field (not in __init__, repr, equality or the file): views of the matrices (no
        # copy), built by every construction and unpickling
        pairs = self._pairs()
        object.__setattr__(self, "_schedule", PiecewiseAffine(
            knots=self.knots, e={k[:-2]: getattr(self, k) for k, _ in pairs},
            g={k[:-2]: getattr(self, k) for _, k in pairs}))

    def __getstate__(self) -> dict:
        """Pickle the fields only: the schedule's views would be pickled as copies of every matrix."""
        state = dict(self.__dict__)
        state.pop("_schedule", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)  # frozen: no __setattr__
        self._set_schedule()

    def _check_continuity(self) -> None:
        """At every interior knot the segments on either side agree (to KNOT_CONTINUITY_RTOL)."""
        sched, k = self._schedule, self._schedule.knots
        for ke, kg in self._pairs():
            name = ke[:-2]
            for s in range(1, k.size - 1):
                with np.errstate(over="ignore", invalid="ignore"):
                    (left,) = sched.at(k[s], name, segment=s - 1)
                    (right,) = sched.at(k[s], name, segment=s)
                    jump = float(np.abs(left - right).max())
                scale = max(1.0, float(np.abs(left).max()))
                # written so that NaN (an overflowed schedule: inf - inf) fails: NaN compares false
                if not (math.isfinite(scale) and jump <= KNOT_CONTINUITY_RTOL * scale):
                    raise ArtifactError(f"{ke}/{kg}: expected the segments to agree at the knot F_x = {k[s]} N, "
                                        f"got a jump of {jump:.3g} (largest entry {scale:.3g})")

    def _pairs(self) -> list[tuple[str, str]]:
        """The ``(M_e, M_g)`` key pairs of this artifact: the eight of MATRIX_KEYS, and Lw when present."""
        pairs = [(MATRIX_KEYS[i], MATRIX_KEYS[i + 1]) for i in range(0, len(MATRIX_KEYS), 2)]
        if self.Lw_e is not None:
            pairs.append(OPTIONAL_KEYS)
        return pairs

    def _scheduled(self, ke: str, kg: str):
        """Yield ``(s, F_x, M_e[s] + F_x M_g[s])`` at both ends of every segment (overflow gives inf, no warning)."""
        sched, name = self._schedule, ke[:-2]
        k = sched.knots
        for s in range(sched.n_segments):
            for F in (float(k[s]), float(k[s + 1])):
                with np.errstate(over="ignore", invalid="ignore"):
                    (M,) = sched.at(F, name, segment=s)
                yield s, F, M

    def _check_schedule_finite(self) -> None:
        # the schedule is affine on each segment, so it is finite on the whole range when it is at the ends
        for ke, kg in self._pairs():
            for s, F, M in self._scheduled(ke, kg):
                idx = _first_outside(M, math.inf)
                if idx is not None:
                    raise ArtifactError(f"{ke}/{kg}: expected a finite schedule {ke} + F_x {kg}, got {float(M[idx])} "
                                        f"at index {idx}, F_x = {F} N (segment {s}): the product overflows")

    @staticmethod
    def _check_meta(meta: Any) -> dict:
        if not isinstance(meta, dict):
            raise ArtifactError(f"meta: expected a dict, got {type(meta).__name__}")
        meta = dict(meta)
        version = meta.setdefault("format_version", FORMAT_VERSION)
        if version not in SUPPORTED_FORMAT_VERSIONS or isinstance(version, bool):
            raise ArtifactError(f"meta['format_version']: expected one of {SUPPORTED_FORMAT_VERSIONS}, got {version!r}")
        if "u_limit_V" in meta:
            u = meta["u_limit_V"]
            if not isinstance(u, (int, float)) or isinstance(u, bool) or not (math.isfinite(u) and u > 0):
                raise ArtifactError(f"meta['u_limit_V']: expected a finite number > 0 V, got {u!r}")
        try:
            json.dumps(meta, allow_nan=False)
        except (TypeError, ValueError, RecursionError) as exc:
            raise ArtifactError(f"meta: expected JSON-serialisable (no NaN), got {type(exc).__name__}: {exc}") from None
        return meta

    def check_limits(self, limits: ArtifactLimits = DEFAULT_LIMITS) -> None:
        """Check this artifact against ``limits`` (:meth:`load` does, after the checks of construction).

        Not run on construction: an artifact built in memory (synthesis, tests) is held to the
        structural and finiteness checks only; call this to hold it to a rig's limits too.

        Parameters
        ----------
        limits
            The bounds (:class:`ArtifactLimits`).

        Raises
        ------
        ArtifactError
            Naming the key, the value and the accepted bound (``ArtifactLimits.<field>``).
        """
        lim = limits
        if not isinstance(lim, ArtifactLimits):
            raise TypeError(f"limits: expected an ArtifactLimits, got {type(lim).__name__}")
        if not self.n_states <= lim.max_states:
            raise ArtifactError(f"A_e: {self.n_states} states (shape {self.A_e.shape}); expected at most "
                                f"{lim.max_states} (ArtifactLimits.max_states)")
        if not self.n_segments <= lim.max_segments:
            raise ArtifactError(f"F_x_knots: {self.n_segments} segments; expected at most {lim.max_segments} "
                                f"(ArtifactLimits.max_segments)")
        lo, hi = lim.Ts_range_s
        if not lo <= self.Ts <= hi:
            raise ArtifactError(f"Ts: {self.Ts:g} s; expected {lo:g} s <= Ts <= {hi:g} s (ArtifactLimits.Ts_range_s)")
        if "u_limit_V" in self.meta and not self.meta["u_limit_V"] <= lim.max_u_limit_V:
            raise ArtifactError(f"meta['u_limit_V']: {self.meta['u_limit_V']:g} V; expected 0 V < u_limit_V <= "
                                f"{lim.max_u_limit_V:g} V (ArtifactLimits.max_u_limit_V)")
        pairs = self._pairs()
        for ke, kg in pairs:
            _check_entries(ke, getattr(self, ke), lim.max_entry_abs)
            _check_entries(kg, getattr(self, kg), lim.max_entry_abs)
        for ke, kg in pairs:
            for s, F, M in self._scheduled(ke, kg):
                _check_entries(f"{ke} + F_x {kg}", M, lim.max_entry_abs, f" at F_x = {F:g} N (segment {s})")
        if math.isinf(lim.max_spectral_radius):
            return
        # once per knot (segment s's right end: the next segment's left end agrees to KNOT_CONTINUITY_RTOL),
        # by spectral_radius_bound: matrix products (BLAS, the GIL released) rather than eigvals (LAPACK
        # through numpy holds the GIL: ~90 ms per 256 x 256 on this machine, which stalled the rig's
        # e-stop thread for as long)
        bound = lim.max_spectral_radius
        names = ("Ad", ANTI_WINDUP_NAME, "Cd") if self.Lw_e is not None else ("Ad",)
        for i, F in enumerate(float(f) for f in self.knots):
            s = max(0, i - 1)
            with np.errstate(over="ignore", invalid="ignore"):  # overflow only with max_entry_abs = inf
                Ad, *LwCd = self._schedule.at(F, names, segment=s)
                checks = [("Ad_e + F_x Ad_g", Ad)]
                if LwCd:  # the saturated loop: x+ = (Ad - Lw Cd) x + ...
                    checks.append(("Ad - Lw Cd (anti-windup)", Ad - LwCd[0] @ LwCd[1]))
            for what, M in checks:
                rho = spectral_radius_bound(M)
                if not rho <= bound:
                    raise ArtifactError(f"{what} at F_x = {F:g} N (segment {s}) has spectral radius {rho:.6g} "
                                        f"per sample; expected <= {bound:g} (ArtifactLimits.max_spectral_radius)")

    def __eq__(self, other: object) -> bool:
        """Equal when every matrix, scalar and the meta dict are equal (``sha256`` is not compared)."""
        if not isinstance(other, ControllerArtifact):
            return NotImplemented
        for k in MATRIX_KEYS + OPTIONAL_KEYS + (KNOTS_KEY,):
            a, b = getattr(self, k), getattr(other, k)
            if (a is None) != (b is None) or (a is not None and not np.array_equal(a, b)):
                return False
        return all(getattr(self, k) == getattr(other, k) for k in SCALAR_KEYS) and self.meta == other.meta

    __hash__ = None  # type: ignore[assignment]  # holds arrays: not hashable

    # -- dimensions ---------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Number of controller states n."""
        return int(self.A_e.shape[-1])

    @property
    def n_y(self) -> int:
        """Number of controller inputs (measured voltages, V)."""
        return int(self.B_e.shape[-1])

    @property
    def n_u(self) -> int:
        """Number of controller outputs (real-time output voltages, V)."""
        return int(self.C_e.shape[-2])

    @property
    def n_segments(self) -> int:
        """Number of affine segments of the schedule (1: the affine controller of the paper)."""
        return 1 if self.A_e.ndim == 2 else int(self.A_e.shape[0])

    @property
    def knots(self) -> NDArray[np.float64]:
        """The segment boundaries in N, ``[F_x_min, ..., F_x_max]`` (two entries when affine)."""
        if self.F_x_knots is None:
            return np.array([self.F_x_min, self.F_x_max])
        return np.array(self.F_x_knots)

    @property
    def schedule(self) -> PiecewiseAffine:
        """The matrices as one :class:`~rt_core.schedule.PiecewiseAffine` (read-only views, no copy).

        Names ``"A", "B", "C", "D"`` (continuous), ``"Ad", "Bd", "Cd", "Dd"`` (discrete) and ``"Lw"`` when
        the artifact has anti-windup: ``schedule.e["Ad"][s]`` is the file's ``Ad_e`` of segment s, 3-D
        also for an affine artifact (one segment). Knots :attr:`knots` (N).
        """
        return self._schedule  # type: ignore[attr-defined]  # set in __post_init__

    def segment_of(self, F_x: float) -> int:
        """Index of the segment that holds F_x (N); loads outside the range map to the end segments."""
        return self._schedule.segment_of(F_x)

    def segment(self, keys: tuple[str, ...], s: int) -> tuple[NDArray, ...]:
        """The 2-D matrices of segment ``s`` for file keys ``keys`` (e.g. ``("A_e", "A_g")``), read-only."""
        out = []
        for k in keys:
            name, part = k[:-2], k[-2:]
            if part not in ("_e", "_g") or name not in self._schedule.e:
                raise KeyError(f"segment: unknown matrix key {k!r}; expected one of "
                               f"{[n + p for n in self._schedule.names for p in ('_e', '_g')]}")
            e, g = self._schedule.segment(s, name)
            out.append(e if part == "_e" else g)
        return tuple(out)

    @property
    def has_anti_windup(self) -> bool:
        """True when the artifact carries an anti-windup gain Lw."""
        return self.Lw_e is not None

    # -- evaluation -----------------------------------------------------------------
    def discrete_at(self, F_x: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Evaluate the discrete matrices at a load, without clamping.

        Parameters
        ----------
        F_x
            Axial load in N.

        Returns
        -------
        tuple of ndarray
            ``(Ad, Bd, Cd, Dd)`` with ``Ad = Ad_e + F_x Ad_g`` etc. (new arrays).
        """
        return self._schedule.at(F_x, DISCRETE_NAMES)  # type: ignore[return-value]

    def continuous_at(self, F_x: float) -> tuple[NDArray, NDArray, NDArray, NDArray]:
        """Evaluate the continuous matrices at a load, without clamping.

        Parameters
        ----------
        F_x
            Axial load in N.

        Returns
        -------
        tuple of ndarray
            ``(A_c, B_c, C_c, D_c)`` with ``A_c = A_e + F_x A_g`` etc.
        """
        return self._schedule.at(F_x, CONTINUOUS_NAMES)  # type: ignore[return-value]

    def anti_windup_at(self, F_x: float) -> NDArray[np.float64]:
        """Return ``Lw(F_x) = Lw_e + F_x Lw_g`` (of F_x's segment), zeros ``(n, n_u)`` when the artifact has none."""
        if self.Lw_e is None:
            return np.zeros((self.n_states, self.n_u))
        return self._schedule.at(F_x, ANTI_WINDUP_NAME)[0]

    def to_control(self, F_x: float, discrete: bool = False) -> control.StateSpace:
        """The controller frozen at load F_x as a python-control ``StateSpace`` (not real-time safe).

        Parameters
        ----------
        F_x
            Axial load in N, finite. Not clamped, like :meth:`continuous_at`: outside
            ``[F_x_min, F_x_max]`` the end segment's affine map is extrapolated (no controller was
            designed there).
        discrete
            False: the continuous controller ``(A_c, B_c, C_c, D_c)`` at F_x (``dt = 0``). True: the
            discrete one ``(Ad, Bd, Cd, Dd)`` at F_x with ``dt = Ts``.

        Returns
        -------
        control.StateSpace
            Inputs ``y[0], y[1], ...`` (measured voltages, V), outputs ``u[0], u[1], ...`` (V).

        Raises
        ------
        ImportError
            When python-control is not installed (rt_core does not need it; it is imported here only).
        ValueError
            When F_x is not a finite number.
        """
        f = float(F_x)
        if not math.isfinite(f):
            raise ValueError(f"F_x: expected a finite load in N (design range [F_x_min, F_x_max] = "
                             f"[{self.F_x_min:g}, {self.F_x_max:g}] N), got {F_x!r}")
        try:
            import control  # lazily: rt_core must not import python-control (or its scipy) at import time
        except ImportError as exc:
            raise ImportError("ControllerArtifact.to_control needs python-control (pip install control); "
                              "the rest of rt_core does not") from exc
        A, B, C, D = self.discrete_at(f) if discrete else self.continuous_at(f)
        return control.ss(A, B, C, D, self.Ts if discrete else 0,
                          inputs=[f"y[{i}]" for i in range(self.n_y)], outputs=[f"u[{i}]" for i in range(self.n_u)])

    # -- file I/O -------------------------------------------------------------------
    def to_arrays(self) -> dict[str, NDArray]:
        """Return the dict of arrays written to the ``.npz`` file (documented in docs/artifact.md)."""
        out: dict[str, NDArray] = {k: np.asarray(getattr(self, k)) for k in MATRIX_KEYS}
        out.update({k: np.asarray(getattr(self, k), dtype=np.float64) for k in SCALAR_KEYS})
        if self.Lw_e is not None:
            out["Lw_e"] = np.asarray(self.Lw_e)
            out["Lw_g"] = np.asarray(self.Lw_g)
        if self.F_x_knots is not None:
            out[KNOTS_KEY] = np.asarray(self.F_x_knots)
        out[_META_KEY] = np.asarray(json.dumps(self.meta, sort_keys=True, allow_nan=False))
        return out

    def save(self, path: str | os.PathLike[str]) -> pathlib.Path:
        """Write the artifact to ``path`` atomically (temporary file in the same folder, then ``os.replace``).

        Parameters
        ----------
        path
            Destination; ``.npz`` is the conventional suffix (``np.savez`` would
            append it to a bare name, this method does not).

        Returns
        -------
        pathlib.Path
            The path written.
        """
        dest = pathlib.Path(path)
        dest.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{dest.name}.", suffix=".tmp", dir=dest.parent)
        try:
            with os.fdopen(fd, "wb") as fh:
                np.savez(fh, **self.to_arrays())
                fh.flush()
                os.fsync(fh.fileno())
            os.replace(tmp, dest)
        except BaseException:
            if os.path.exists(tmp):
                os.unlink(tmp)
            raise
        return dest

    @classmethod
    def load(cls, path: str | os.PathLike[str], limits: ArtifactLimits = DEFAULT_LIMITS) -> "ControllerArtifact":
        """Read and validate an artifact file, within ``limits``.

        The checks run in this order, each before anything larger is read: the file's size; the zip
        directory (member count, names, compression, each member's declared size and their sum); every
        member's ``.npy`` header (dtype, shape, size, the state and segment counts); only then the
        arrays, each decompressed with a cap at its declared size (CRC-checked); then the checks of
        construction and :meth:`check_limits`.

        Parameters
        ----------
        path
            An ``.npz`` file written by :meth:`save`.
        limits
            The bounds the file must keep (:class:`ArtifactLimits`; default :data:`DEFAULT_LIMITS`).

        Returns
        -------
        ControllerArtifact
            With :attr:`sha256` set to the digest of the file's bytes.

        Raises
        ------
        ArtifactError
            When the file is not a readable zip/npz (truncated, tampered), holds a pickled object
            array, misses a key or has an unknown one, exceeds a limit, or fails any check of
            :meth:`__post_init__` (shape, finiteness, version, ranges). The message names the file,
            the key, the value and what is accepted.
        FileNotFoundError
            When ``path`` does not exist.
        """
        if not isinstance(limits, ArtifactLimits):
            raise TypeError(f"limits: expected an ArtifactLimits, got {type(limits).__name__}")
        p = pathlib.Path(path)
        try:
            data = _read_file_bounded(p, limits)
            digest = hashlib.sha256(data).hexdigest()
            arrays = _read_npz_bounded(data, limits)
            del data  # the file's bytes are not needed past here: construction copies every array once more
            meta = _parse_meta(arrays.pop(_META_KEY))
            if KNOTS_KEY in arrays and meta["format_version"] == 1:
                raise ArtifactError(f"format_version 1 has no '{KNOTS_KEY}' (segmented artifacts are format 2)")
            # magnitudes before construction: its knot check multiplies entries, and an entry of 1e307
            # should be named as such, not as the NaN jump its overflow makes
            for key in MATRIX_KEYS + OPTIONAL_KEYS:
                if key in arrays and arrays[key].dtype.kind in "fiu":
                    _check_entries(key, arrays[key], limits.max_entry_abs)
            art = cls(**arrays, meta=meta, sha256=digest)
            art.check_limits(limits)
        except ArtifactError as exc:
            raise ArtifactError(f"{p}: {exc}") from None
        return art


def _read_file_bounded(p: pathlib.Path, limits: ArtifactLimits) -> bytes:
    """The file's bytes, refused above ``limits.max_file_bytes`` (by fstat, and by a capped read)."""
    cap = limits.max_file_bytes
    with open(p, "rb") as fh:
        size = os.fstat(fh.fileno()).st_size
        if not size <= cap:
            raise ArtifactError(f"file size {size} bytes; expected at most {cap} (ArtifactLimits.max_file_bytes)")
        data = fh.read(cap + 1)  # a file that grows after the fstat is still cut at cap + 1
    if len(data) > cap:
        raise ArtifactError(f"file size over {cap} bytes while reading; expected at most {cap} "
                            f"(ArtifactLimits.max_file_bytes)")
    if not data.startswith(b"PK\x03\x04"):
        # np.load would treat a non-zip file as a pickle; say what it is instead
        raise ArtifactError(f"expected a readable .npz (zip) file, got {len(data)} bytes without a zip header")
    return data


class _NpyHeader(NamedTuple):
    """One member's ``.npy`` header, and where its data starts and how long it is."""

    shape: tuple[int, ...]
    fortran_order: bool
    dtype: np.dtype
    offset: int  #: bytes of magic and header before the data
    nbytes: int  #: bytes of data the header declares


def read_npz_bounded(path: str | os.PathLike[str], *, allowed: frozenset[str], required: frozenset[str],
                     limits: ArtifactLimits = DEFAULT_LIMITS) -> dict[str, NDArray]:
    """The arrays of any ``.npz`` file, read the way :meth:`ControllerArtifact.load` reads one.

    File size, zip directory, ``.npy`` headers and data are each bounded by ``limits`` before the
    next is read; no pickles (object arrays refused); only the keys in ``allowed``, all of
    ``required``. Used for other documented files (``synthesis.lpv``'s plant and controller
    files). Raises :class:`ArtifactError` naming what was wrong.
    """
    data = _read_file_bounded(pathlib.Path(path), limits)
    return _read_npz_bounded(data, limits, allowed, required)


def _read_npz_bounded(data: bytes, limits: ArtifactLimits, allowed: frozenset[str] | None = None,
                      required: frozenset[str] | None = None) -> dict[str, NDArray]:
    """The arrays of an ``.npz`` held in ``data``: zip directory, then headers, then data, each bounded."""
    _check_zip_end_record(data)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            members = _check_members(zf, limits, allowed, required)
            headers = {key: _read_npy_header(zf, info, key) for key, info in members.items()}
            _check_headers(headers, limits)
            return {key: _read_npy_data(zf, members[key], key, headers[key]) for key in members}
    except ArtifactError:
        raise
    except (zipfile.BadZipFile, zipfile.LargeZipFile, EOFError, OSError, ValueError, struct.error, zlib.error,
            NotImplementedError) as exc:
        raise ArtifactError(f"expected a readable .npz (zip) file, got {type(exc).__name__}: {exc}") from None


def _check_zip_end_record(data: bytes) -> None:
    """Entry count and central directory size from the zip's end record, before ``zipfile`` parses the directory.

    The end record (APPNOTE 4.3.16) is the last 22 bytes plus a comment of up to 65535: signature,
    four uint16 (disk, directory disk, entries on this disk, entries in all), the directory's size
    and offset (uint32), the comment length. When a ZIP64 locator (APPNOTE 4.3.15) precedes it,
    ``zipfile`` takes the counts from the ZIP64 record (4.3.14) just before the locator instead, so
    both are bounded, read where ``zipfile`` reads them. ``zipfile`` parses the directory by its size.
    """
    pos = data.rfind(b"PK\x05\x06", max(0, len(data) - (22 + 0xFFFF)))
    if pos < 0 or len(data) - pos < 22:
        raise ArtifactError("expected a readable .npz (zip) file, got no end-of-central-directory record "
                            "(truncated?)")
    records = [struct.unpack_from("<HI", data, pos + 10)]
    loc, rec = pos - 20, pos - 20 - 56
    if rec >= 0 and data[loc:loc + 4] == b"PK\x06\x07" and data[rec:rec + 4] == b"PK\x06\x06":
        records.append(struct.unpack_from("<QQ", data, rec + 32))
    entries = max(r[0] for r in records)
    cd_size = max(r[1] for r in records)
    if not entries <= MAX_MEMBERS:
        raise ArtifactError(f"{entries} zip members; expected at most {MAX_MEMBERS} (one '<key>.npy' per key)")
    if not cd_size <= _MAX_CENTRAL_DIRECTORY_BYTES:
        raise ArtifactError(f"a zip central directory of {cd_size} bytes; expected at most "
                            f"{_MAX_CENTRAL_DIRECTORY_BYTES} ({MAX_MEMBERS} members of up to 1 KiB)")


def _check_members(zf: zipfile.ZipFile, limits: ArtifactLimits, allowed: frozenset[str] | None = None,
                   required: frozenset[str] | None = None) -> dict[str, zipfile.ZipInfo]:
    """Key -> member, from the zip directory alone (nothing decompressed): count, names, methods, sizes."""
    infos = zf.infolist()
    if len(infos) > MAX_MEMBERS:
        raise ArtifactError(f"{len(infos)} zip members; expected at most {MAX_MEMBERS} (one '<key>.npy' per key)")
    members: dict[str, zipfile.ZipInfo] = {}
    unknown = []
    for info in infos:
        name = info.filename
        key = name[:-4] if name.endswith(".npy") else name
        if key not in (_ALL_KEYS if allowed is None else allowed) or not name.endswith(".npy"):
            unknown.append(key)
        elif key in members:
            raise ArtifactError(f"zip member '{name}' appears twice; expected one member per key")
        else:
            members[key] = info
    if unknown:
        raise ArtifactError(f"unknown key(s) {sorted(unknown)}; expected only "
                            f"{sorted(_ALL_KEYS if allowed is None else allowed)}")
    if required is None:
        missing = [k for k in MATRIX_KEYS + SCALAR_KEYS + (_META_KEY,) if k not in members]
        if missing:
            raise ArtifactError(f"missing key(s) {missing}; expected all of {list(MATRIX_KEYS + SCALAR_KEYS)} and 'meta'")
    elif missing := sorted(k for k in required if k not in members):
        raise ArtifactError(f"missing key(s) {missing}; expected all of {sorted(required)}")
    cap = limits.max_unpacked_bytes
    for key, info in members.items():
        if info.compress_type not in _ZIP_METHODS:
            raise ArtifactError(f"{key}: zip compression method {info.compress_type}; expected "
                                f"{' or '.join(f'{m} ({v})' for m, v in _ZIP_METHODS.items())}")
        if info.flag_bits & 0x1:
            raise ArtifactError(f"{key}: an encrypted zip member; expected a plain one")
    _check_unpacked({key: (info.file_size, "declares {} bytes unpacked") for key, info in members.items()}, cap,
                    "the members declare {} bytes unpacked in all")
    return members


def _check_unpacked(sizes: dict[str, tuple[int, str]], cap: int, all_text: str) -> None:
    """Each size and their sum within ``cap`` (``max_unpacked_bytes``); texts name what declared them."""
    total = 0
    for key, (nbytes, text) in sizes.items():
        if not nbytes <= cap:
            raise ArtifactError(f"{key}: {text.format(nbytes)}; expected at most {cap} (ArtifactLimits.max_unpacked_bytes)")
        total += nbytes
    if not total <= cap:
        raise ArtifactError(f"{all_text.format(total)}; expected at most {cap} (ArtifactLimits.max_unpacked_bytes)")


def _read_npy_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str) -> _NpyHeader:
    """Magic and header of one member (a few hundred bytes decompressed), checked against its declared size."""
    readers = {(1, 0): np.lib.format.read_array_header_1_0, (2, 0): np.lib.format.read_array_header_2_0}
    with zf.open(info) as fh:
        try:
            version = np.lib.format.read_magic(fh)
            if version not in readers:
                raise ArtifactError(f"{key}: .npy format version {version}; expected (1, 0) or (2, 0)")
            shape, fortran, dtype = readers[version](fh, max_header_size=_NPY_MAX_HEADER_BYTES)
        except ArtifactError:
            raise
        except (ValueError, TypeError, SyntaxError) as exc:  # numpy's words for a malformed header
            raise ArtifactError(f"{key}: expected a .npy array header, got {type(exc).__name__}: {exc}") from None
        offset = fh.tell()
    if dtype.hasobject:
        raise ArtifactError(f"{key}: expected plain numeric arrays, got dtype {dtype} (object arrays need a pickle; "
                            f"loading uses allow_pickle=False)")
    if key == _META_KEY:
        if dtype.kind != "U" or shape != ():
            raise ArtifactError(f"meta: expected a 0-d unicode (JSON string) array, got dtype {dtype} shape {shape}")
    elif dtype.kind not in "biufc" or dtype.fields is not None or dtype.shape != ():
        raise ArtifactError(f"{key}: expected a numeric (float64) array, got dtype {dtype}")
    if any(d < 0 for d in shape):
        raise ArtifactError(f"{key}: expected non-negative dimensions, got shape {shape}")
    nbytes = math.prod(shape) * dtype.itemsize  # Python ints: no overflow
    if offset + nbytes != info.file_size:
        raise ArtifactError(f"{key}: the zip directory declares {info.file_size} bytes, the .npy header "
                            f"{offset} + {nbytes} (shape {shape}, dtype {dtype}); expected them to agree")
    return _NpyHeader(shape, fortran, dtype, offset, nbytes)


def _check_headers(headers: dict[str, _NpyHeader], limits: ArtifactLimits) -> None:
    """Sizes and dimensions from the headers alone, before any array is read."""
    _check_unpacked({key: (h.nbytes, f"shape {h.shape} of {h.dtype} is {{}} bytes") for key, h in headers.items()},
                    limits.max_unpacked_bytes, "the .npy headers declare {} bytes in all")
    # the state axes of each matrix: A (n, n), B (n, n_y), C (n_u, n), Lw (n, n_u)
    state_axes = {"A": (-2, -1), "B": (-2,), "C": (-1,), "L": (-2,)}
    for key in MATRIX_KEYS + OPTIONAL_KEYS:
        if key not in headers or key[0] not in state_axes:
            continue
        shape = headers[key].shape
        if len(shape) not in (2, 3):
            continue  # construction names the wrong dimensionality
        n = max(shape[a] for a in state_axes[key[0]])
        if not n <= limits.max_states:
            raise ArtifactError(f"{key}: shape {shape} is {n} states; expected at most {limits.max_states} "
                                f"(ArtifactLimits.max_states)")
        if len(shape) == 3 and not shape[0] <= limits.max_segments:
            raise ArtifactError(f"{key}: shape {shape} is {shape[0]} segments; expected at most "
                                f"{limits.max_segments} (ArtifactLimits.max_segments)")
    if KNOTS_KEY in headers and not math.prod(headers[KNOTS_KEY].shape) <= limits.max_segments + 1:
        raise ArtifactError(f"{KNOTS_KEY}: shape {headers[KNOTS_KEY].shape}; expected at most "
                            f"{limits.max_segments + 1} knots (ArtifactLimits.max_segments)")


def _read_npy_data(zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str, header: _NpyHeader) -> NDArray:
    """One member's array, decompressed in chunks and never past its declared size (+1 byte to detect more)."""
    shape, offset, nbytes = header.shape, header.offset, header.nbytes
    # np.empty, not bytearray(nbytes): a zeroed bytearray of a large member is one long memset with the
    # GIL held (35-80 ms measured for 12 MB), which stalls the rig's e-stop thread; pages are touched
    # chunk by chunk below instead
    buf = np.empty(nbytes, dtype=np.uint8)
    view = memoryview(buf)
    with zf.open(info) as fh:
        skipped = len(fh.read(offset))
        if skipped != offset:
            raise ArtifactError(f"{key}: expected a .npy header of {offset} bytes, got {skipped}")
        got = 0
        while got < nbytes:
            chunk = fh.read(min(_READ_CHUNK_BYTES, nbytes - got))
            if not chunk:
                break
            view[got:got + len(chunk)] = chunk
            got += len(chunk)
        if got != nbytes:
            raise ArtifactError(f"{key}: expected {nbytes} bytes of array data (shape {shape}), got {got}")
        if fh.read(1):  # zipfile stops at the declared size; this is the cap if it did not
            raise ArtifactError(f"{key}: expected {info.file_size} bytes unpacked as declared, got more")
    count = math.prod(shape)
    arr = buf.view(header.dtype)[:count] if count else np.empty(0, dtype=header.dtype)
    return arr.reshape(shape, order="F" if header.fortran_order else "C")


def _parse_meta(meta_arr: NDArray) -> dict:
    """The meta dict from its 0-d JSON string array (shape and dtype checked from its header)."""
    try:
        meta = json.loads(str(meta_arr))
    except (json.JSONDecodeError, RecursionError) as exc:
        raise ArtifactError(f"meta: expected a JSON object string, got invalid JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(meta, dict):
        raise ArtifactError(f"meta: expected a JSON object, got {type(meta).__name__}")
    if "format_version" not in meta:
        raise ArtifactError(f"meta['format_version']: expected one of {SUPPORTED_FORMAT_VERSIONS}, got no such key")
    return meta


def schedule_through(knots_N, values) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(M_e, M_g)`` of the piecewise-affine schedule through ``values[i]`` at ``knots_N[i]`` (N).

    Segment s is the affine interpolation between knots s and s+1, so the schedule is continuous
    at the knots by construction. 2-D for two knots (an affine artifact), 3-D (segment, row, col)
    for more: the layout of the matrix keys. One matrix of :meth:`PiecewiseAffine.through`
    (new, writable arrays).
    """
    p = PiecewiseAffine.through(knots_N, [{"M": v} for v in values])
    e, g = p.e["M"], p.g["M"]
    return (np.array(e[0]), np.array(g[0])) if p.n_segments == 1 else (np.array(e), np.array(g))


def random_artifact(
    n_states: int,
    n_y: int = 2,
    n_u: int = 2,
    seed: int = 0,
    *,
    Ts: float = 1.0 / 5000.0,
    F_x_min: float = 337.0,
    F_x_max: float = 5000.0,
    contraction: float = 0.95,
    block_diagonal: bool = True,
    u_limit_V: float | None = None,
    anti_windup: bool = False,
    n_segments: int = 1,
) -> ControllerArtifact:
    """Build a random, stable artifact in the documented format (for tests and benchmarks).

    Stability for every F_x in the design range: the two vertex matrices
    ``Ad(F_x_min)`` and ``Ad(F_x_max)`` are scaled to spectral norm
    ``contraction < 1``; ``Ad(F_x)`` is a convex combination of them, so its
    norm is at most ``contraction`` too (the map is a contraction).

    Parameters
    ----------
    n_states, n_y, n_u
        Dimensions.
    seed
        Seed of ``numpy.random.default_rng``.
    Ts
        Sample time in s.
    F_x_min, F_x_max
        Design range in N.
    contraction
        Spectral-norm bound of the vertex state matrices, in (0, 1).
    block_diagonal
        When ``n_y == n_u`` and ``n_states`` is divisible by ``n_y``, couple
        state block i only to input i and output i, like the paper's two
        decoupled channels.
    u_limit_V
        Stored in ``meta["u_limit_V"]`` when given.
    anti_windup
        When true, add a random anti-windup gain ``Lw`` of modest size.
    n_segments
        1: affine. More: a segmented (format 2) artifact with equally spaced knots, each
        segment the affine interpolation of random knot matrices (stable by the same argument).

    Returns
    -------
    ControllerArtifact
        The continuous matrices are the Euler-consistent placeholders
        ``(Ad - I)/Ts``, ``Bd/Ts``: this helper makes no claim about them.
    """
    if not 0 < contraction < 1:
        raise ValueError(f"contraction: expected in (0, 1), got {contraction}")
    rng = np.random.default_rng(seed)
    mask_A = np.ones((n_states, n_states))
    mask_B = np.ones((n_states, n_y))
    mask_C = np.ones((n_u, n_states))
    if block_diagonal and n_y == n_u and n_states % n_y == 0:
        blk = n_states // n_y
        ch = np.repeat(np.arange(n_y), blk)
        mask_A = (ch[:, None] == ch[None, :]).astype(float)
        mask_B = (ch[:, None] == np.arange(n_y)[None, :]).astype(float)
        mask_C = mask_B.T.copy()
    mask_D = np.eye(n_u, n_y) if block_diagonal and n_y == n_u else np.ones((n_u, n_y))

    def vertex_A() -> NDArray:
        m = rng.standard_normal((n_states, n_states)) * mask_A
        return m * (contraction / np.linalg.norm(m, 2))

    if n_segments < 1:
        raise ValueError(f"n_segments: expected >= 1, got {n_segments}")
    knots = np.linspace(F_x_min, F_x_max, n_segments + 1)

    def schedule(make) -> tuple[NDArray, NDArray]:
        """Random matrices at the knots, joined affinely per segment."""
        return schedule_through(knots, [make() for _ in knots])

    Ad_e, Ad_g = schedule(vertex_A)
    Bd_e, Bd_g = schedule(lambda: rng.standard_normal((n_states, n_y)) * mask_B * 0.3)
    Cd_e, Cd_g = schedule(lambda: rng.standard_normal((n_u, n_states)) * mask_C * 0.3)
    Dd_e, Dd_g = schedule(lambda: rng.standard_normal((n_u, n_y)) * mask_D * 0.1)
    eye = np.eye(n_states)
    meta: dict[str, Any] = {"format_version": FORMAT_VERSION, "source": "rt_core.artifact.random_artifact", "seed": seed}
    if u_limit_V is not None:
        meta["u_limit_V"] = float(u_limit_V)
    kw: dict[str, Any] = {}
    if anti_windup:
        kw["Lw_e"], kw["Lw_g"] = schedule(lambda: rng.standard_normal((n_states, n_u)) * mask_B * 0.05)
    if n_segments > 1:
        kw["F_x_knots"] = knots
    return ControllerArtifact(
        A_e=(Ad_e - eye) / Ts, A_g=Ad_g / Ts, B_e=Bd_e / Ts, B_g=Bd_g / Ts,
        C_e=Cd_e, C_g=Cd_g, D_e=Dd_e, D_g=Dd_g,
        Ad_e=Ad_e, Ad_g=Ad_g, Bd_e=Bd_e, Bd_g=Bd_g, Cd_e=Cd_e, Cd_g=Cd_g, Dd_e=Dd_e, Dd_g=Dd_g,
        Ts=Ts, F_x_min=F_x_min, F_x_max=F_x_max, gamma=1.0, meta=meta, **kw,
    )
