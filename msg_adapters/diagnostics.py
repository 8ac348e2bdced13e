"""A solve or plant report -> ``diagnostic_msgs/DiagnosticArray``.

This adapter never raises: diagnostics exist to report trouble, so a
non-finite value is shown as text ('nan', 'inf'), an unknown level becomes
ERROR and a bad stamp becomes time zero, each noted in the message.
"""

from __future__ import annotations

import enum
import math
import numbers
from collections.abc import Mapping

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from msg_adapters.stamps import Stamp, as_time
from msg_adapters.validation import AdapterError


class DiagnosticLevel(enum.IntEnum):
    """Levels of ``diagnostic_msgs/DiagnosticStatus``."""

    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


DiagnosticValue = float | int | str | bool


def format_value(value: object) -> str:
    """Return a diagnostics string for a value: 9 significant digits for floats, 'nan'/'inf' as such."""
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        v = float(value)
        return format(v, ".9g") if math.isfinite(v) else str(v)
    return str(value)


def diagnostics_from_report(
    name: str,
    level: int,
    message: str,
    values: Mapping[str, DiagnosticValue],
    stamp: Stamp,
    hardware_id: str = "vhmpc",
) -> DiagnosticArray:
    """Return a diagnostics message with one status holding ``values`` as key/value pairs.

    Parameters
    ----------
    name : str
        Status name, e.g. ``'vhmpc_planner: solve'``.
    level : int
        A ``DiagnosticLevel`` (0 OK, 1 WARN, 2 ERROR, 3 STALE).
    message : str
        One-line summary.
    values : mapping of str to float, int, str or bool
        Report fields, in order; floats keep 9 significant digits.
    stamp : builtin_interfaces.msg.Time or float
        Header stamp ([s] if a float).
    hardware_id : str
        Hardware identifier of the status.

    Returns
    -------
    diagnostic_msgs.msg.DiagnosticArray
        Exactly one ``DiagnosticStatus``.
    """
    notes = []
    try:
        lvl = DiagnosticLevel(int(level))
    except (TypeError, ValueError):
        lvl = DiagnosticLevel.ERROR
        notes.append(f"invalid level {level!r}")
    try:
        header_stamp = as_time(stamp)
    except (AdapterError, TypeError, ValueError):
        header_stamp = Time()
        notes.append(f"invalid stamp {stamp!r}")
    if not isinstance(values, Mapping):
        notes.append(f"values of type {type(values).__name__} dropped")
        values = {}
    status = DiagnosticStatus()
    status.level = bytes([lvl])
    status.name = str(name)
    status.hardware_id = str(hardware_id)
    status.message = "; ".join([str(message), *notes]) if notes else str(message)
    status.values = [KeyValue(key=str(k), value=format_value(v)) for k, v in values.items()]
    msg = DiagnosticArray()
    msg.header.stamp = header_stamp
    msg.status = [status]
    return msg
