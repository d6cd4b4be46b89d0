"""One place for the checks on numbers a user gives (flags, config fields, API arguments): each returns the value
normalised or raises ValueError naming the argument and the rule."""

from __future__ import annotations

import math
import numbers
from typing import Any


def is_int(v: Any) -> bool:
    """An integer that is not a bool (numpy integers count: they register as numbers.Integral)."""
    return isinstance(v, numbers.Integral) and not isinstance(v, bool)


def is_number(v: Any) -> bool:
    """A finite real number that is not a bool."""
    return isinstance(v, numbers.Real) and not isinstance(v, bool) and math.isfinite(v)


def positive_int(name: str, v: Any) -> int:
    """v as int, if it is an integer >= 1."""
    if not is_int(v) or v < 1:
        raise ValueError(f"{name} must be a positive integer, got {v!r}")
    return int(v)


def nonneg_int(name: str, v: Any) -> int:
    """v as int, if it is an integer >= 0."""
    if not is_int(v) or v < 0:
        raise ValueError(f"{name} must be an integer >= 0, got {v!r}")
    return int(v)


def positive_number(name: str, v: Any) -> float:
    """v as float, if it is a finite number > 0."""
    if not is_number(v) or v <= 0:
        raise ValueError(f"{name} must be a positive number, got {v!r}")
    return float(v)


def finite_nonneg(name: str, v: Any, allow_inf: bool = False) -> float:
    """v as float, if it is a finite number >= 0 (or +inf, where allow_inf says it means "never")."""
    if not (is_number(v) or (allow_inf and v == math.inf and not isinstance(v, bool))) or v < 0:
        raise ValueError(f"{name} must be a non-negative number, got {v!r}")
    return float(v)


def finite(name: str, v: Any) -> float:
    """v as float, if it is a finite number."""
    if not is_number(v):
        raise ValueError(f"{name} must be a finite number, got {v!r}")
    return float(v)


def int_list(text: str) -> tuple[int, ...]:
    """'2,1,0' -> (2, 1, 0): the one parser of comma-separated integers (step lists, batch sizes, down_dims)."""
    try:
        return tuple(int(x) for x in str(text).split(",") if x.strip())
    except ValueError:
        raise ValueError(f"expected comma-separated integers like 2,1,0, got {text!r}") from None
