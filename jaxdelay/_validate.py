"""Input checks shared by the public entry points.

Every check raises ``ValueError`` naming the offending field and the allowed range, and runs on
concrete (host) values before anything is traced or computed: bad input is an error, a diverging
draw is not.
"""

from __future__ import annotations

import reprlib

import numpy as np

#: How error messages echo a value: a 50 MB string or a list of a million numbers is shown by its first
#: ~200 characters or first 10 items, with ``...``, not repeated whole on one line.
_SHORT = reprlib.Repr()
_SHORT.maxstring = _SHORT.maxother = _SHORT.maxlong = 200
_SHORT.maxlist = _SHORT.maxtuple = _SHORT.maxdict = _SHORT.maxset = _SHORT.maxfrozenset = 10
_SHORT.maxlevel = 4


def shown(value) -> str:
    """``repr(value)`` cut to about 200 characters (and 10 items per list or table) with ``...``: what an
    error message says it got."""
    return _SHORT.repr(value)


def choice(name: str, value, allowed) -> str:
    """``value``, which must be one of the strings ``allowed``."""
    allowed = tuple(allowed)
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {shown(value)}")
    return value


def as_float_array(name: str, value) -> np.ndarray:
    """``value`` as a float64 array whose every entry is finite."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name} must be a real number or array of real numbers, got {shown(value)}") from err
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {shown(value)}")
    return arr


def positive(name: str, value) -> np.ndarray:
    """A finite array with every entry > 0."""
    arr = as_float_array(name, value)
    if not np.all(arr > 0):
        raise ValueError(f"{name} must be > 0, got {shown(value)}")
    return arr


def non_negative(name: str, value) -> np.ndarray:
    """A finite array with every entry >= 0."""
    arr = as_float_array(name, value)
    if not np.all(arr >= 0):
        raise ValueError(f"{name} must be >= 0, got {shown(value)}")
    return arr


def non_negative_int(name: str, value) -> np.ndarray:
    """An int64 array of whole numbers >= 0 (floats such as 3.0 are accepted, 3.5 is not)."""
    arr = np.asarray(value)
    if arr.dtype == np.bool_ or not (np.issubdtype(arr.dtype, np.integer) or np.issubdtype(arr.dtype, np.floating)):
        raise ValueError(f"{name} must be a whole number >= 0, got {shown(value)}")
    if np.issubdtype(arr.dtype, np.floating) and not np.all(np.isfinite(arr) & (arr == np.round(arr))):
        raise ValueError(f"{name} must be a whole number >= 0, got {shown(value)}")
    arr = arr.astype(np.int64)
    if not np.all(arr >= 0):
        raise ValueError(f"{name} must be a whole number >= 0, got {shown(value)}")
    return arr


def common_length(arrays: dict[str, np.ndarray], others: str) -> int | None:
    """The first-axis length that every array of ``arrays`` (display name -> array) shares, ``None`` for none.

    A ``ValueError`` names the first array whose length differs: ``"{name} has 3 draws but other {others}
    have 2"``.
    """
    size = None
    for name, arr in arrays.items():
        if size is None:
            size = arr.shape[0]
        elif arr.shape[0] != size:
            raise ValueError(f"{name} has {arr.shape[0]} draws but other {others} have {size}")
    return size


def batch_size(fields: dict[str, np.ndarray]) -> int | None:
    """The common leading length of the batched (1-D) fields, ``None`` when all are scalars.

    Scalars broadcast; every non-scalar field must be 1-D with the same length.
    """
    batched = {name: arr for name, arr in fields.items() if arr.ndim != 0}
    for name, arr in batched.items():
        if arr.ndim != 1:
            raise ValueError(f"{name} must be a scalar or a 1-D array of draws, got shape {arr.shape}")
    size = common_length(batched, "fields")
    if size == 0:
        raise ValueError("a batch needs at least one draw, got arrays of length 0")
    return size
