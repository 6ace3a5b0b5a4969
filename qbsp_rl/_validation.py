"""Parameter checks shared by every public entry point, with one message form and one rule for the error kind.

Message form (scikit-learn's)::

    The 'n_particles' parameter of QBSPForest must be an int >= 1. Got 0 instead.

Rule for the error kind:

* a value of the wrong *type* (a str where an int is expected, a float for an int, ``True`` for a count,
  ``None`` where ``None`` is not allowed, a non-callable where a callable is expected) raises ``TypeError``;
* a value of the right type that is outside the allowed set (``0`` for an int >= 1, ``"foo"`` for one of a
  few options, ``nan`` for a finite float) raises ``ValueError``.

The errors raised here are :class:`ParameterTypeError` and :class:`ParameterValueError`, subclasses of
``TypeError`` and ``ValueError`` that also share the marker :class:`InvalidParameterError`, so the command line
can tell a user's bad argument (one line, exit status 2) from a library bug (a traceback).

NumPy scalars count as their Python kinds (``np.int64`` is an int, ``np.float32`` a float); ``bool`` is never
accepted as a number. Every check returns the value converted to the plain Python type, so callers store
``int``/``float``/``bool``, never NumPy scalars.

Examples
--------
>>> check_int(3, "batch_size", "distill", low=1)
3
>>> check_int(0, "batch_size", "distill", low=1)
Traceback (most recent call last):
...
qbsp_rl._validation.ParameterValueError: The 'batch_size' parameter of distill must be an int >= 1. Got 0 instead.
>>> check_int(2.0, "batch_size", "distill", low=1)
Traceback (most recent call last):
...
qbsp_rl._validation.ParameterTypeError: The 'batch_size' parameter of distill must be an int >= 1. Got 2.0 instead.
>>> check_float(0.5, "beta", "distill", low=0, high=1)
0.5
"""
from __future__ import annotations

import math
from numbers import Integral, Real

import numpy as np

__all__ = ["InvalidParameterError", "ParameterTypeError", "ParameterValueError", "check_int", "check_float", "check_probability", "check_bool", "check_option", "check_callable",
           "check_key", "param_message"]


class InvalidParameterError(Exception):
    """Marker shared by every parameter error raised through this module."""


class ParameterTypeError(InvalidParameterError, TypeError):
    """A parameter of the wrong type."""


class ParameterValueError(InvalidParameterError, ValueError):
    """A parameter of the right type outside its allowed values."""


def param_message(name: str, owner: str, expected: str, value) -> str:
    """The one message form: ``The 'name' parameter of owner must be expected. Got value instead.``"""
    return f"The {name!r} parameter of {owner} must be {expected}. Got {value!r} instead."


def _is_int(value) -> bool:
    return isinstance(value, Integral) and not isinstance(value, bool)


def _is_real(value) -> bool:
    return isinstance(value, Real) and not isinstance(value, bool)


def _num(x) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _bounds_text(kind: str, low, high, low_open: bool = False, high_open: bool = False) -> str:
    if low is not None and high is not None:
        left, right = "(" if low_open else "[", ")" if high_open else "]"
        return f"{kind} in {left}{_num(low)}, {_num(high)}{right}"
    if low is not None:
        return f"{kind} {'>' if low_open else '>='} {_num(low)}"
    if high is not None:
        return f"{kind} {'<' if high_open else '<='} {_num(high)}"
    return kind


def _with_none(expected: str, allow_none: bool) -> str:
    return f"{expected} or None" if allow_none else expected


def check_int(value, name: str, owner: str, *, low: int | None = None, high: int | None = None,
              allow_none: bool = False):
    """``value`` as an ``int`` within ``[low, high]`` (either bound optional), or ``None`` if allowed.

    Examples
    --------
    >>> check_int(None, "eval_every", "distill", low=1, allow_none=True) is None
    True
    >>> import numpy as np
    >>> type(check_int(np.int64(5), "n", "f", low=0))
    <class 'int'>
    """
    expected = _with_none(_bounds_text("an int", low, high), allow_none)
    if value is None and allow_none:
        return None
    if not _is_int(value):
        raise ParameterTypeError(param_message(name, owner, expected, value))
    if (low is not None and value < low) or (high is not None and value > high):
        raise ParameterValueError(param_message(name, owner, expected, value))
    return int(value)


def check_float(value, name: str, owner: str, *, low: float | None = None, high: float | None = None,
                low_open: bool = False, high_open: bool = False, allow_none: bool = False):
    """``value`` as a finite ``float`` within the given bounds (ints are accepted), or ``None`` if allowed.

    Examples
    --------
    >>> check_float(1, "temperature", "f", low=0, low_open=True)
    1.0
    >>> check_float(float("nan"), "temperature", "f", low=0, low_open=True)
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterValueError: The 'temperature' parameter of f must be a finite float > 0. Got nan instead.
    """
    expected = _with_none(_bounds_text("a float" if low is not None and high is not None else "a finite float",
                                       low, high, low_open, high_open), allow_none)
    if value is None and allow_none:
        return None
    if not _is_real(value):
        raise ParameterTypeError(param_message(name, owner, expected, value))
    v = float(value)
    if (not math.isfinite(v) or (low is not None and (v <= low if low_open else v < low))
            or (high is not None and (v >= high if high_open else v > high))):
        raise ParameterValueError(param_message(name, owner, expected, value))
    return v


def check_probability(value, name: str, owner: str, *, allow_none: bool = False):
    """``value`` as a ``float`` in [0, 1].

    Examples
    --------
    >>> check_probability(2, "epsilon", "distill")
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterValueError: The 'epsilon' parameter of distill must be a float in [0, 1]. Got 2 instead.
    """
    return check_float(value, name, owner, low=0, high=1, allow_none=allow_none)


def check_bool(value, name: str, owner: str) -> bool:
    """``value`` as a ``bool`` (NumPy booleans accepted; ints are not).

    Examples
    --------
    >>> check_bool(1, "select_best", "distill")
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterTypeError: The 'select_best' parameter of distill must be a bool. Got 1 instead.
    """
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ParameterTypeError(param_message(name, owner, "a bool", value))


def check_option(value, name: str, owner: str, options):
    """``value`` if it is one of ``options`` (compared with ``==``; a str option needs a str).

    Examples
    --------
    >>> check_option("dagger", "mode", "distill", ("dagger", "teacher"))
    'dagger'
    >>> check_option("viper", "mode", "distill", ("dagger", "teacher"))
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterValueError: The 'mode' parameter of distill must be one of ('dagger', 'teacher'). Got 'viper' instead.
    """
    options = tuple(options)
    expected = f"one of {options}"
    kinds = {type(o) for o in options}
    if not any(isinstance(value, k) for k in kinds):
        raise ParameterTypeError(param_message(name, owner, expected, value))
    if value not in options:
        raise ParameterValueError(param_message(name, owner, expected, value))
    return value


def check_callable(value, name: str, owner: str, *, allow_none: bool = False):
    """``value`` if it is callable (or ``None`` if allowed).

    Examples
    --------
    >>> check_callable(3, "callback", "distill", allow_none=True)
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterTypeError: The 'callback' parameter of distill must be a callable or None. Got 3 instead.
    """
    if value is None and allow_none:
        return None
    if not callable(value):
        raise ParameterTypeError(param_message(name, owner, _with_none("a callable", allow_none), value))
    return value


def check_key(value, name: str, owner: str):
    """``value`` if it is a tensordict key: a str or a non-empty tuple of str.

    Examples
    --------
    >>> check_key(("next", "observation"), "observation_key", "QBSPActor")
    ('next', 'observation')
    >>> check_key(3, "observation_key", "QBSPActor")
    Traceback (most recent call last):
    ...
    qbsp_rl._validation.ParameterTypeError: The 'observation_key' parameter of QBSPActor must be a str or a tuple of str. Got 3 instead.
    """
    if isinstance(value, str) or (isinstance(value, tuple) and value and all(isinstance(k, str) for k in value)):
        return value
    raise ParameterTypeError(param_message(name, owner, "a str or a tuple of str", value))
