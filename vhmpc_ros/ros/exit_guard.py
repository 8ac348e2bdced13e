"""A bound on a node's middleware teardown that holds even when the teardown holds the GIL.

Destroying a node or a context ends in the middleware (Fast DDS), which can hang:
CI saw the plant stop its loop on SIGINT and then sit in ``destroy_node`` until it
was killed, 20 s later. The hanging call is native code that does not release the
GIL, so no Python thread, timer or signal handler can run while it hangs.

:class:`ExitGuard` therefore leaves Python out. It arms two timers that run in C:
faulthandler's watchdog thread, which prints every thread's Python stack to stderr
under a ``Timeout (h:mm:ss)!`` header, and a POSIX timer (``timer_create`` with
``SIGEV_THREAD``) whose notification calls libc's ``_exit`` with the exit status
as its argument, a little later. A teardown that finishes in time cancels both.
"""

from __future__ import annotations

import ctypes
import faulthandler
import sys

DUMP_LEAD_S = 0.2  # the stack dump comes this long before the exit
_SIGEV_THREAD = 2
_CLOCK_MONOTONIC = 1


class _Sigval(ctypes.Union):
    _fields_ = [("sival_int", ctypes.c_int), ("sival_ptr", ctypes.c_void_p)]


class _SigeventThread(ctypes.Structure):
    _fields_ = [("function", ctypes.c_void_p), ("attributes", ctypes.c_void_p)]


class _SigeventUnion(ctypes.Union):
    _fields_ = [("pad", ctypes.c_int * 12), ("thread", _SigeventThread)]


class _Sigevent(ctypes.Structure):
    _fields_ = [
        ("value", _Sigval),
        ("signo", ctypes.c_int),
        ("notify", ctypes.c_int),
        ("un", _SigeventUnion),
    ]


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("interval", _Timespec), ("value", _Timespec)]


class ExitGuard:
    """Exit the process with ``status`` if it is still alive ``limit_s`` from now.

    ``cancel()`` disarms it. Without a libc ``timer_create`` (not Linux) only the
    stack dump is armed, and ``exits`` is False.
    """

    def __init__(self, limit_s: float, status: int) -> None:
        if not limit_s > DUMP_LEAD_S:
            raise ValueError(f"limit_s must exceed {DUMP_LEAD_S} s, got {limit_s}")
        self.limit_s = limit_s
        self.status = status
        for stream in (sys.stdout, sys.stderr):
            stream.flush()  # _exit does not flush Python's buffers
        faulthandler.dump_traceback_later(limit_s - DUMP_LEAD_S, repeat=False, file=sys.stderr)
        self._timer = _arm_exit_timer(limit_s, status)
        self.exits = self._timer is not None

    def cancel(self) -> None:
        """Disarm the dump and the exit."""
        faulthandler.cancel_dump_traceback_later()
        if self._timer is not None:
            ctypes.CDLL(None).timer_delete(self._timer)
            self._timer = None


def _arm_exit_timer(limit_s: float, status: int) -> ctypes.c_void_p | None:
    """Arm a one-shot monotonic timer that calls ``_exit(status)``; return it, or None if unavailable."""
    libc = ctypes.CDLL(None, use_errno=True)
    if not hasattr(libc, "timer_create"):
        return None
    event = _Sigevent()
    event.value.sival_ptr = status  # _exit(int) receives the sigval in its first argument register
    event.notify = _SIGEV_THREAD
    event.un.thread.function = ctypes.cast(libc._exit, ctypes.c_void_p).value
    timer = ctypes.c_void_p()
    if libc.timer_create(_CLOCK_MONOTONIC, ctypes.byref(event), ctypes.byref(timer)) != 0:
        return None
    whole = int(limit_s)
    spec = _Itimerspec(value=_Timespec(whole, int((limit_s - whole) * 1e9)))
    if libc.timer_settime(timer, 0, ctypes.byref(spec), None) != 0:
        libc.timer_delete(timer)
        return None
    return timer


# Interpreter finalization after a ROS process's main returned is bounded too: it ends in
# Fast DDS's static destructors (DomainParticipantFactory's sleeps, seen under gdb), which a
# process cannot bound otherwise.
FINALIZE_LIMIT_S = 3.0


def bound_exit(status: int, limit_s: float = FINALIZE_LIMIT_S) -> int:
    """Arm an uncancelled :class:`ExitGuard` for what follows (finalization) and return ``status``.

    For a console script's entry only (``raise SystemExit(bound_exit(main()))``): the
    process ends with ``status`` at the latest ``limit_s`` from now, whatever it is
    doing, so never call it in a process that goes on with other work (a test run).
    """
    ExitGuard(limit_s, status)
    return status
