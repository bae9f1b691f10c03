"""The checks of plain settings at the user boundary, in one place.

Every setting the core takes from a user goes through one of these, so a refusal reads
the same wherever it is raised and ``True`` never passes for an integer:

- ``is_int``, ``is_real``: the type tests (numpy scalars accepted, bools refused);
- ``positive_int``, ``horizon``, ``real``: scalar settings, returned as ``int``/``float``;
- ``as_real_array``: an array of real numbers (strings, objects and complex refused);
- ``bounds``: a ``(low, high)`` pair broadcast to a width, ordered.

Each takes the exception class to raise (``error=``, an ``InputError`` unless given), so a
declaration refuses with a ``DeclarationError`` and ``derive_inverse`` with an
``InverseError``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .errors import InputError

__all__ = ["is_int", "is_real", "positive_int", "horizon", "real", "as_real_array", "bounds"]


def is_int(value: Any) -> bool:
    """An integer (Python or numpy), not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def is_real(value: Any) -> bool:
    """A real scalar (Python or numpy int or float), not a bool."""
    return isinstance(value, int | float | np.integer | np.floating) and not isinstance(
        value, bool | np.bool_)


def positive_int(value: Any, name: str, *, minimum: int = 1, hint: str = "",
                 error: type[Exception] = InputError) -> int:
    """``value`` as an ``int`` of at least ``minimum``, or ``error``.

    ``hint`` is put after "a positive integer" in the message (e.g. " (or None for ...)").
    """
    if not (is_int(value) and value >= minimum):
        what = "a positive integer" if minimum == 1 else f"an integer >= {minimum}"
        raise error(f"{name} must be {what}{hint}, got {value!r}.")
    return int(value)


def horizon(value: Any, owner: str = "", *, error: type[Exception] = InputError) -> int:
    """A horizon (low-level steps per high-level step): an integer >= 1, ``True`` refused.

    ``owner`` prefixes the name in the message ("Hierarchy" gives "Hierarchy horizon").
    """
    name = f"{owner} horizon" if owner else "horizon"
    if not (is_int(value) and value >= 1):
        raise error(f"{name} must be a positive integer, got {value!r}; it counts the "
                    f"low-level steps per high-level step.")
    return int(value)


def real(value: Any, name: str, *, minimum: float | None = None, strict: bool = True,
         error: type[Exception] = InputError, what: str = "a finite real number") -> float:
    """A finite real scalar (numpy scalars accepted, bools refused), as ``float``.

    With ``minimum``, the value must be above it (``strict``) or at least it. ``what``
    names the kind of number in the message.
    """
    ok = is_real(value) and bool(np.isfinite(value))
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        raise error(
            f"{name} must be {what}{bound}, got {value!r}"
            + (f" of type {type(value).__name__}" if not is_real(value) else "")
            + "."
        )
    return float(value)


def _what(x: Any, arr: np.ndarray | None) -> str:
    if arr is None:
        return type(x).__name__
    kind = {"U": "strings", "S": "bytes", "O": "Python objects", "c": "complex numbers",
            "M": "datetimes", "m": "timedeltas", "V": "raw records"}.get(arr.dtype.kind)
    return f"{type(x).__name__} of dtype {arr.dtype}" + (f" ({kind})" if kind else "")


# Arrays that are the controller's states or decisions: never boolean.
_REAL_ONLY = ("states", "targets", "actions", "goals", "init", "state_fn's output",
              "action_fn's output")


def as_real_array(
    x: Any, name: str, *, error: type[Exception] = InputError, expected: str = "array"
) -> np.ndarray:
    """``x`` as a float ndarray, refusing what is not real numbers.

    Strings, objects and complex values are refused with ``error`` (the imaginary part is
    never dropped silently); integers are converted, and so are booleans except for the
    controller's states, targets, actions, goals and starting goals (``name`` one of
    ``_REAL_ONLY``), where a boolean array is a mask passed by mistake. ``expected`` names
    what was wanted in the message ("array", "matrix", ...).
    """
    try:
        raw = np.asarray(x)
    except (TypeError, ValueError) as err:  # ragged nested lists
        raise error(
            f"{name} must be a real numeric {expected} (floats), got {type(x).__name__} that "
            f"is not a regular array ({str(err).rstrip('.')}); give every row the same length."
        ) from err
    if raw.dtype.kind == "b" and name in _REAL_ONLY:
        what = name.split("'")[0]
        raise error(
            f"{name} is a boolean array, but the controller's {what} are real numbers; if "
            f"True/False are meant as 1/0, convert with .astype(float)."
        )
    if raw.dtype.kind == "c":
        raise error(
            f"{name} must be real, got {_what(x, raw)}; pass the real part explicitly "
            f"(np.real) if the imaginary part is meant to be zero."
        )
    if raw.dtype.kind not in "biuf":
        if raw.dtype.kind == "O":
            try:
                conv = raw.astype(float)
            except (TypeError, ValueError):
                conv = None
            if conv is not None:
                return conv
        hint = ("parse text into numbers before passing it" if raw.dtype.kind in "US"
                else "convert it to numbers first")
        raise error(
            f"{name} must be a real numeric {expected} (floats), got {_what(x, raw)}; {hint}."
        )
    return raw.astype(float, copy=False)


def bounds(low: Any, high: Any, width: int, *, names: tuple[str, str] = ("low", "high"),
           owner: str = "", label: str | None = None, finite: bool = True,
           strict: bool = False, error: type[Exception] = InputError
           ) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` as float arrays of shape ``(width,)`` (a scalar is broadcast).

    ``finite`` refuses NaN and inf (otherwise only NaN: an infinite bound is no bound);
    ``strict`` asks ``low < high`` in every component, else ``low <= high``. ``names``
    and ``owner`` name the two in messages ("Hierarchy goal_low"), ``label`` the pair
    ("Hierarchy goal bounds"; default ``"{owner} {low}/{high}"``).
    """
    prefix = f"{owner} " if owner else ""
    out = []
    for name, b in zip(names, (low, high), strict=True):
        arr = as_real_array(b, f"{prefix}{name}", error=error,
                            expected=f"scalar or length-{width} array")
        if arr.ndim == 0:
            arr = np.full(width, float(arr))
        if arr.shape != (width,):
            raise error(
                f"{prefix}{name} has shape {arr.shape} but the goal has {width} "
                f"component(s); pass a scalar or an array of length {width}."
            )
        out.append(arr.astype(np.float64, copy=True))
    lo, hi = out
    usable = np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) if finite else not (
        np.any(np.isnan(lo)) or np.any(np.isnan(hi)))
    ordered = np.all(hi > lo) if strict else np.all(hi >= lo)
    if not (usable and ordered):
        kind = "finite " if finite else ""
        rel = "<" if strict else "<="
        pair = label if label is not None else f"{prefix}{names[0]}/{names[1]}"
        raise error(
            f"{pair} need {kind}{names[0]} {rel} {names[1]} in every component, got {lo} "
            f"and {hi}."
        )
    return lo, hi
