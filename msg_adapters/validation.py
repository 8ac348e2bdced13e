"""The adapters' single exception type and the checks every adapter shares."""

from __future__ import annotations

from collections.abc import Collection

import numpy as np


class AdapterError(ValueError):
    """A message or array cannot be converted; ``str(error)`` says why."""


def as_finite_array(values: object, shape: tuple[int, ...], what: str) -> np.ndarray:
    """Return ``values`` as a float array of ``shape``, or raise AdapterError.

    Parameters
    ----------
    values : array_like
        Numbers to check.
    shape : tuple of int
        Required shape; ``-1`` matches any length along that axis.
    what : str
        Name used in the error message.

    Returns
    -------
    numpy.ndarray
        A float64 copy of ``values``.
    """
    try:
        arr = np.array(values, dtype=float)
    except (TypeError, ValueError) as exc:
        raise AdapterError(f"{what}: not an array of numbers ({exc})") from exc
    if arr.ndim != len(shape) or any(n != -1 and n != m for n, m in zip(shape, arr.shape, strict=True)):
        wanted = "x".join("n" if n == -1 else str(n) for n in shape) or "scalar"
        raise AdapterError(f"{what}: expected shape {wanted}, got {arr.shape}")
    require_finite(arr, what)
    return arr


def require_finite(values: np.ndarray, what: str, labels: list[str] | None = None) -> None:
    """Raise AdapterError naming the first non-finite entry of ``values``.

    Parameters
    ----------
    values : numpy.ndarray
        Numbers to check, any shape.
    what : str
        Name used in the error message.
    labels : list of str, optional
        Names of the entries of the flattened array, used in the message.
    """
    flat = np.asarray(values, dtype=float).ravel()
    bad = np.flatnonzero(~np.isfinite(flat))
    if bad.size:
        i = int(bad[0])
        index = tuple(int(k) for k in np.unravel_index(i, np.shape(values)))
        where = labels[i] if labels is not None else f"entry {index}"
        raise AdapterError(f"{what}: non-finite value {flat[i]} at {where}")


def require_frame(frame_id: str, allowed: Collection[str], what: str) -> None:
    """Raise AdapterError if ``frame_id`` is not one of ``allowed``."""
    if frame_id not in allowed:
        choices = ", ".join(repr(f) for f in sorted(allowed))
        raise AdapterError(f"{what}: frame {frame_id!r} is not accepted (expected {choices})")
