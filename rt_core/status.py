"""Status bit-words of the real-time path.

The compiled step and the loops never raise; they return an integer bit-word.
This module gives those bits their names on the Python side. The same bits are
carried in the ``status`` field of the actuator frame (see ``docs/protocol.md``):
the low byte holds the :class:`StepStatus` of the step that produced ``u``, the
high byte holds :class:`LoopStatus` bits added by the loop.
"""

from __future__ import annotations

from enum import IntEnum, IntFlag

__all__ = ["StepStatus", "LoopStatus", "FrameError", "ExitCode", "WaitStrategy"]


class StepStatus(IntFlag):
    """Bits returned by the compiled controller step.

    Attributes
    ----------
    OK
        Nothing to report: F_x was inside the design range, the inputs were
        finite and the output was not saturated.
    FX_CLAMPED
        F_x was outside ``[F_x_min, F_x_max]`` and was clamped to the nearer
        end before the matrices were interpolated.
    NONFINITE_INPUT
        ``y`` or ``F_x`` held a NaN or an infinity. The safe output 0 V was
        written and the state was held (not updated).
    SATURATED
        At least one output channel exceeded ``u_limit_V`` in magnitude and was
        clipped; the anti-windup term was applied to the state update.
    NONFINITE_STATE
        The updated state or the output would have been non-finite (an
        unstable or corrupt controller). The safe output 0 V was written and
        the state was held.
    SENSOR_STUCK
        A strain channel of ``y`` has been bit-identical for at least the
        configured number of samples (``make_limits(stuck_samples=...)``):
        a frozen or disconnected amplifier (a live, noisy signal never
        repeats that long). The step itself is unchanged (the output stays
        bounded by the limit and the anti-windup); acting on it is the
        caller's rule (the rig daemon goes to 0 V, docs/daemon.md).
    LOAD_STUCK
        The same for the load cell's ``F_x``: the scheduling signal is
        frozen, so the matrices may belong to another load.
    """

    OK = 0
    FX_CLAMPED = 1
    NONFINITE_INPUT = 2
    SATURATED = 4
    NONFINITE_STATE = 8
    SENSOR_STUCK = 16
    LOAD_STUCK = 32


class LoopStatus(IntFlag):
    """Bits the loop adds to the high byte of the actuator frame's status.

    Attributes
    ----------
    SEQ_GAP
        The sensor frame answered by this actuator frame did not carry the
        sequence number following the previous valid sensor frame.
    PREV_MISS
        The previous cycle missed its budget (actuator frame sent later than
        the budget after its sensor frame arrived).
    """

    SEQ_GAP = 1 << 8
    PREV_MISS = 1 << 9


class FrameError(IntEnum):
    """Why a received frame was rejected (returned by the frame validators).

    Attributes
    ----------
    NONE
        The frame is valid.
    SIZE
        The frame did not have the fixed size of its kind.
    MAGIC
        The first four bytes were not the magic of the expected frame kind.
    VERSION
        The protocol version field differs from ``PROTOCOL_VERSION``.
    NONFINITE
        The header is valid but a floating-point field is NaN or infinite.
        The loop answers such a sensor frame with the safe output (0 V,
        ``StepStatus.NONFINITE_INPUT``) so that the actuator is driven to a
        known value, and counts it as malformed.
    """

    NONE = 0
    SIZE = 1
    MAGIC = 2
    VERSION = 3
    NONFINITE = 4


class ExitCode(IntEnum):
    """Why a loop returned.

    Attributes
    ----------
    STOPPED
        Stop was requested through the control array.
    MAX_CYCLES
        The configured number of cycles was served.
    RECV_ERROR
        ``zmq_recv`` failed with an error other than EAGAIN/EINTR (for example
        the socket or context was closed under the loop).
    """

    STOPPED = 0
    MAX_CYCLES = 1
    RECV_ERROR = 2


class WaitStrategy(IntEnum):
    """How a loop waits for the next sensor frame.

    Attributes
    ----------
    BLOCK
        Blocking receive: the thread sleeps in the kernel until libzmq signals
        a message (costs an OS wake-up per cycle, frees the CPU).
    SPIN
        Non-blocking receive in a tight loop (lowest wake-up latency within a
        process; across processes on few cores it competes with libzmq's I/O
        threads).
    SPIN_THEN_BLOCK
        Spin for ``spin_us`` microseconds, then fall back to a blocking receive.
    """

    BLOCK = 0
    SPIN = 1
    SPIN_THEN_BLOCK = 2
