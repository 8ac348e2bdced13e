"""Time in float seconds <-> ``builtin_interfaces/Time``."""

from __future__ import annotations

import math

from builtin_interfaces.msg import Time

from msg_adapters.validation import AdapterError

NS_PER_S = 1_000_000_000
SEC_MAX = 2**31 - 1  # Time.sec is int32

Stamp = Time | float
"""A stamp argument: a Time message or seconds as a float (an ``rclpy.time.Time`` also works)."""


def time_from_seconds(t_s: float) -> Time:
    """Return the ``Time`` message of ``t_s`` seconds, rounded to the nanosecond.

    Parameters
    ----------
    t_s : float
        Time [s], finite, in ``[0, 2**31)``.

    Returns
    -------
    builtin_interfaces.msg.Time
        ``sec`` and ``nanosec`` with ``0 <= nanosec < 1e9``.
    """
    try:
        t_s = float(t_s)
    except (TypeError, ValueError) as exc:
        raise AdapterError(f"stamp: {t_s!r} is not a time in seconds") from exc
    if not math.isfinite(t_s):
        raise AdapterError(f"stamp: non-finite time {t_s}")
    # Range first: t_s * 1e9 overflows to infinity for huge finite t_s.
    if not 0 <= t_s < SEC_MAX + 1:
        raise AdapterError(f"stamp: time {t_s} s is outside [0, {SEC_MAX}] s")
    sec, nanosec = divmod(round(t_s * NS_PER_S), NS_PER_S)
    if not 0 <= sec <= SEC_MAX:
        raise AdapterError(f"stamp: time {t_s} s is outside [0, {SEC_MAX}] s")
    return Time(sec=int(sec), nanosec=int(nanosec))


def seconds_from_time(stamp: Time) -> float:
    """Return the stamp as float seconds."""
    return stamp.sec + stamp.nanosec / NS_PER_S


def as_time(stamp: Stamp) -> Time:
    """Return ``stamp`` as a ``Time`` (a copy if it already is one)."""
    if hasattr(stamp, "to_msg"):  # rclpy.time.Time, e.g. node.get_clock().now()
        stamp = stamp.to_msg()
    if isinstance(stamp, Time):
        if not 0 <= stamp.nanosec < NS_PER_S:
            raise AdapterError(f"stamp: nanosec {stamp.nanosec} is outside [0, 1e9)")
        return Time(sec=stamp.sec, nanosec=stamp.nanosec)
    return time_from_seconds(stamp)
