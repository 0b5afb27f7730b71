"""Small input checks shared by every stage (one place for the same logic)."""

from __future__ import annotations

import numpy as np

from .errors import InputError

__all__ = ["as_batch", "finite_array", "increasing_grid"]


def finite_array(name: str, value, *, shape: tuple | None = None) -> np.ndarray:
    """Return ``value`` as a float array, raising :class:`InputError` on NaN/inf or a wrong shape.

    ``shape`` may contain ``None`` for a free dimension.
    """
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{name} must be numeric, got {value!r}") from exc
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():  # the method: np.all's wrapper costs more than the test here
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise InputError(f"{name} contains NaN or inf (first at index {tuple(int(i) for i in bad)})")
    return arr


def as_batch(name: str, value, width: int) -> tuple[np.ndarray, bool]:
    """Accept one sample ``(width,)`` or a batch ``(N, width)``.

    Returns the batch as ``(N, width)`` and whether the input was a single sample,
    so callers can give back the matching shape.
    """
    arr = finite_array(name, value)
    if arr.ndim == 1 and arr.shape[0] == width:
        return arr[None, :], True
    if arr.ndim == 2 and arr.shape[1] == width:
        return arr, False
    raise InputError(f"{name} must have shape ({width},) or (N, {width}), got {arr.shape}")


def increasing_grid(name: str, t) -> np.ndarray:
    """A 1-D, finite, strictly increasing time grid."""
    arr = finite_array(name, t)
    if arr.ndim != 1 or arr.size < 2:
        raise InputError(f"{name} must be a 1-D grid of at least 2 times, got shape {arr.shape}")
    steps = np.diff(arr)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0))
        raise InputError(f"{name} must be strictly increasing; {name}[{i + 1}] = {arr[i + 1]} <= {name}[{i}] = {arr[i]}")
    return arr
