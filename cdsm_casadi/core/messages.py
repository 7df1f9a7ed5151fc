"""Values in messages: plain numbers, whatever type they arrive as.

Under numpy 2 the repr of a numpy scalar names its type (``np.float64(0.18)``), and a tuple or a
list of them prints that way too, so ``f"got {x!r}"`` tells a user ``got np.float64(0.18)``.
Every message of the package puts a value through :func:`show` instead of ``!r``::

    raise ValueError(f"CurveDS: k_tc must be positive and finite, got {show(k_tc)}")
    # CurveDS: k_tc must be positive and finite, got -0.18      (for -0.18 or np.float64(-0.18))

Strings keep their quotes (``show("wxyz") == "'wxyz'"``), as with ``!r``.

Layer 0 (foundation): the standard library only (numpy values are recognised by their
``item``/``tolist`` methods, so the ctypes evaluators can use this without more imports).
"""
from __future__ import annotations

__all__ = ["plain", "show"]


def plain(value):
    """``value`` with numpy scalars as Python numbers and numpy arrays as (nested) lists, inside
    tuples, lists and dicts too; anything else as it is."""
    if hasattr(value, "dtype") and hasattr(value, "tolist"):     # a numpy array or scalar
        return value.tolist()
    if isinstance(value, (tuple, list)):
        return type(value)(plain(v) for v in value) if type(value) in (tuple, list) else value
    if isinstance(value, dict):
        return {plain(k): plain(v) for k, v in value.items()}
    return value


def show(value) -> str:
    """``repr(value)`` for a message, with numbers plain: ``0.18`` for ``np.float64(0.18)``,
    ``[0.1, 0.2]`` for an array, ``(1, 2)`` for a tuple of ``np.int64``; strings quoted."""
    return repr(plain(value))
