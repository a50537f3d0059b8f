"""Checks of scalar fields and arguments: one helper for every config dataclass and entry.

``number(label, value, ...)`` and ``flag(label, value)`` check one Python scalar (a config
field, a static argument such as ``k`` or a seed) and return it; a failure raises
:class:`InvalidValue` with a message that names ``label`` (``"ViewConfig.num_views"``,
``"knn: k"``), what it must be and the value given::

    ViewConfig.num_views must be an integer >= 0, got 2.5 (a float)
    SceneSizeRule.sigma must lie in (0, 1), got 1.25
    ChamferNormalOptions.max_sq_dist must be a positive number (> 0), got nan (must not be NaN)

These run in plain Python on Python/NumPy scalars, so they are the same under ``jax.jit``
(the values they see are static there: config fields, shapes, ``k``). A traced array is not
a scalar here and is rejected. No project imports (layer 0 of tests/test_imports.py).
"""

from __future__ import annotations

import math
import numbers
from typing import Any, Optional

import jax
import numpy as np

__all__ = ["InvalidValue", "number", "flag", "seed", "one_of"]


class InvalidValue(ValueError, TypeError):
    """A field or argument that is not what it must be (the message names it and the value).

    Both a ValueError and a TypeError: a wrong type and a wrong value are one kind of mistake
    here, and callers that caught either one before keep catching it.
    """


def _is_bool(value: Any) -> bool:
    return isinstance(value, (bool, np.bool_))


def _describe(integer: bool, finite: bool, low, high, low_open: bool, high_open: bool) -> str:
    bounded = low is not None and high is not None  # finite by its bounds: "finite" says nothing more
    noun = "integer" if integer else ("finite number" if finite and not bounded else "number")
    if low == 0 and low_open and high is None:
        return f"a positive {noun} (> 0)"
    article = "an" if noun[0] in "aeiou" else "a"
    if low is not None and high is not None:
        return f"{article} {noun} in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    if low is not None:
        return f"{article} {noun} {'>' if low_open else '>='} {low:g}"
    if high is not None:
        return f"{article} {noun} {'<' if high_open else '<='} {high:g}"
    return f"{article} {noun}"


def number(label: str, value: Any, *, integer: bool = False, finite: bool = True, positive: bool = False,
           low: Optional[float] = None, high: Optional[float] = None, low_open: bool = False,
           high_open: bool = False) -> Any:
    """``value`` if it is a real number (an integer when ``integer``) within the bounds, else InvalidValue.

    Args:
      label: what the message calls the value, e.g. ``"AdaptConfig.batch_size"`` or ``"knn: k"``.
      value: a Python or NumPy scalar; bools, strings, None, complex numbers and arrays fail.
      integer: require an integer (``2.0`` fails: a float where a count is meant is a slip).
      finite: reject ±inf (NaN is always rejected).
      positive: shorthand for ``low=0, low_open=True``.
      low, high: bounds; ``low_open`` / ``high_open`` make them strict.

    Returns:
      ``value`` unchanged (an ``int`` for a NumPy integer when ``integer``).
    """
    if positive:
        low, low_open = 0, True
    description = _describe(integer, finite and not integer, low, high, low_open, high_open)
    kind = numbers.Integral if integer else numbers.Real
    if isinstance(value, jax.core.Tracer):
        raise InvalidValue(f"{label} must be {description} known when tracing (a Python number: a static "
                           f"argument under jax.jit), got a traced value {value!r}")
    if _is_bool(value) or not isinstance(value, kind):
        raise InvalidValue(f"{label} must be {description}, got {value!r} (a {type(value).__name__})")
    if integer:
        value = int(value)
    elif math.isnan(value):
        raise InvalidValue(f"{label} must be {description}, got {value!r} (must not be NaN)")
    elif finite and math.isinf(value):
        raise InvalidValue(f"{label} must be {description}, got {value!r} (must be finite)")
    too_low = low is not None and (value <= low if low_open else value < low)
    too_high = high is not None and (value >= high if high_open else value > high)
    if too_low or too_high:
        if low is not None and high is not None:
            interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
            raise InvalidValue(f"{label} must lie in {interval}, got {value!r}")
        raise InvalidValue(f"{label} must be {description}, got {value!r}")
    return value


def flag(label: str, value: Any) -> bool:
    """``value`` if it is ``True`` or ``False`` (a NumPy bool too), else InvalidValue (1, "yes" fail)."""
    if not _is_bool(value):
        raise InvalidValue(f"{label} must be True or False, got {value!r}")
    return bool(value)


def one_of(label: str, value: Any, options: tuple) -> Any:
    """``value`` if it is one of ``options``, else InvalidValue listing them (``repr`` of each)."""
    if not any(value == option and type(value) is type(option) for option in options):
        raise InvalidValue(f"{label} must be one of {', '.join(map(repr, options))}, got {value!r}")
    return value


def seed(label: str, value: Any) -> int:
    """A random seed: an integer >= 0 (NumPy's ``SeedSequence`` rejects negatives), else InvalidValue."""
    return number(label, value, integer=True, low=0)
