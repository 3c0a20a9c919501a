"""ctypes bindings to libc and to the libzmq that pyzmq loaded, callable from numba nopython code.

Not real-time safe to import (loads libraries); the bound functions themselves are
plain C calls. Pointers are passed as ``uint64`` addresses (``arr.ctypes.data``
in compiled code, ``socket.underlying`` for a pyzmq socket), so that numba
types every argument as an integer. Linux x86-64/aarch64 (LP64) only.

Functions that call these bindings cannot be cached by numba (a ctypes
function is a "dynamic global"), so the loops are compiled when first used.
"""

from __future__ import annotations

import ctypes
import glob
import os
import sys

import numpy as np
import zmq
from numba import njit

__all__ = [
    "libzmq_path",
    "zmq_send",
    "zmq_recv",
    "zmq_errno",
    "clock_gettime",
    "clock_nanosleep",
    "now_ns",
    "recv_block",
    "recv_nowait",
    "sleep_until_ns",
    "CLOCK_MONOTONIC",
    "TIMER_ABSTIME",
    "ZMQ_DONTWAIT",
    "EAGAIN",
    "EINTR",
]

if sys.byteorder != "little":  # the compiled frame code reads fields in native order
    raise ImportError(f"rt_core needs a little-endian host, got {sys.byteorder}")

CLOCK_MONOTONIC = 1  # <time.h>; the clock of time.monotonic_ns() on Linux
TIMER_ABSTIME = 1
ZMQ_DONTWAIT = int(zmq.DONTWAIT)
EAGAIN = int(zmq.EAGAIN)
EINTR = 4


def libzmq_path() -> str:
    """Return the path of the libzmq shared library pyzmq has loaded into this process.

    Looks in ``/proc/self/maps`` first (exactly the library pyzmq uses), then in
    the ``pyzmq.libs`` folder beside the ``zmq`` package, then the ``zmq``
    package folder.

    Raises
    ------
    FileNotFoundError
        When no libzmq can be found.
    """
    import zmq.backend.cython._zmq  # noqa: F401  (makes sure libzmq is mapped)

    try:
        with open("/proc/self/maps") as fh:
            for line in fh:
                path = line.rsplit(None, 1)[-1]
                if "libzmq" in os.path.basename(path) and ".so" in path:
                    return path
    except OSError:
        pass
    here = os.path.dirname(zmq.__file__)
    for pattern in (os.path.join(here, os.pardir, "pyzmq.libs", "libzmq*.so*"), os.path.join(here, "**", "libzmq*.so*")):
        hits = sorted(glob.glob(pattern, recursive=True))
        if hits:
            return os.path.realpath(hits[0])
    raise FileNotFoundError(f"libzmq: expected the library pyzmq ships (near {here}), found none")


def _bind(lib: ctypes.CDLL, name: str, restype, argtypes):
    fn = getattr(lib, name)
    fn.restype = restype
    fn.argtypes = argtypes
    return fn


_u64 = ctypes.c_uint64
_libzmq = ctypes.CDLL(libzmq_path())
_libc = ctypes.CDLL(None, use_errno=True)

#: int zmq_send(void *socket, const void *buf, size_t len, int flags)
zmq_send = _bind(_libzmq, "zmq_send", ctypes.c_int, [_u64, _u64, ctypes.c_size_t, ctypes.c_int])
#: int zmq_recv(void *socket, void *buf, size_t len, int flags); returns the full message size (may exceed len)
zmq_recv = _bind(_libzmq, "zmq_recv", ctypes.c_int, [_u64, _u64, ctypes.c_size_t, ctypes.c_int])
#: int zmq_errno(void)
zmq_errno = _bind(_libzmq, "zmq_errno", ctypes.c_int, [])
#: int clock_gettime(clockid_t, struct timespec *)
clock_gettime = _bind(_libc, "clock_gettime", ctypes.c_int, [ctypes.c_int, _u64])
#: int clock_nanosleep(clockid_t, int flags, const struct timespec *req, struct timespec *rem)
clock_nanosleep = _bind(_libc, "clock_nanosleep", ctypes.c_int, [ctypes.c_int, ctypes.c_int, _u64, _u64])


@njit(nogil=True)
def now_ns(ts):  # pragma: no cover - compiled
    """CLOCK_MONOTONIC in ns (compiled); ``ts`` is a preallocated int64[2] timespec."""
    clock_gettime(CLOCK_MONOTONIC, ts.ctypes.data)
    return ts[0] * 1000000000 + ts[1]


@njit(nogil=True)
def sleep_until_ns(t_ns, ts):  # pragma: no cover - compiled
    """Sleep until CLOCK_MONOTONIC reaches ``t_ns`` (absolute; compiled); ``ts`` is int64[2] scratch."""
    ts[0] = t_ns // 1000000000
    ts[1] = t_ns % 1000000000
    rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts.ctypes.data, 0)
    while rc == EINTR:
        rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, ts.ctypes.data, 0)
    return rc


@njit(nogil=True)
def _recv(sock, raw, flags):  # pragma: no cover - compiled
    n = zmq_recv(sock, raw.ctypes.data, raw.shape[0], flags)
    if n >= 0:
        return n
    e = zmq_errno()
    if e == EAGAIN or e == EINTR:
        return -1
    return -2


@njit(nogil=True)
def recv_block(sock, raw):  # pragma: no cover - compiled
    """Blocking ``zmq_recv`` into uint8 ``raw`` (bounded by the socket's RCVTIMEO).

    Returns the message size (may exceed ``raw``: truncated), -1 on timeout/EINTR, -2 on another error.
    """
    return _recv(sock, raw, 0)


@njit(nogil=True)
def recv_nowait(sock, raw):  # pragma: no cover - compiled
    """Non-blocking ``zmq_recv``: the message size, -1 when none is queued (EAGAIN), -2 on an error."""
    return _recv(sock, raw, ZMQ_DONTWAIT)


def timespec() -> np.ndarray:
    """Return a zeroed int64[2] array to use as a ``struct timespec``."""
    return np.zeros(2, dtype=np.int64)
