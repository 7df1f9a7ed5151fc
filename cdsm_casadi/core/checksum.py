"""The checksum of a parameter vector, in Python and as generated C (one definition for both).

    params_checksum(P) = FNV-1a 64-bit over the little-endian IEEE-754 bytes of the doubles of P,
                         in order (offset basis 0xcbf29ce484222325, prime 0x100000001b3)

A generated evaluator carries the checksum of the parameters it was generated with (its
manifest, a header macro) and a C function computing it (:func:`checksum_c_source`), so a
deployment can tell that the P it hands the library is the P the manifest describes: a
truncated, reordered or stale parameter file changes it. It detects accidents, not attacks
(FNV is no cryptographic hash). Bytes, not values: ``-0.0`` and ``0.0`` differ, and so do NaNs
with other payloads; a vector that went through ``repr``/``float`` or JSON unchanged keeps it.

Layer 0 (foundation): numpy only (the ctypes evaluators use it).
"""
from __future__ import annotations

import numpy as np

__all__ = ["CHECKSUM_ALGORITHM", "FNV_OFFSET", "FNV_PRIME", "params_checksum", "checksum_hex", "checksum_c_source"]

#: the name manifests give the algorithm (beside the 16 hex digits of each checksum)
CHECKSUM_ALGORITHM = "fnv1a-64 of the float64 little-endian bytes"
#: FNV-1a 64-bit offset basis and prime
FNV_OFFSET = 0xCBF29CE484222325
FNV_PRIME = 0x100000001B3
_MASK = (1 << 64) - 1


def params_checksum(P) -> int:
    """FNV-1a 64-bit of the doubles of ``P`` (any array-like; flattened in C order, i.e. as
    given for a vector), over their little-endian IEEE-754 bytes, in order. An int in [0, 2⁶⁴).

    Raises ValueError for something that is not an array of real numbers."""
    try:
        a = np.asarray(P, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"params_checksum: P must be an array of numbers, got {type(P).__name__}") from None
    h = FNV_OFFSET
    for b in a.astype("<f8", copy=False).ravel().tobytes():
        h = ((h ^ b) * FNV_PRIME) & _MASK
    return h


def checksum_hex(h: int) -> str:
    """The 16 lowercase hex digits of a checksum (how manifests store it: JSON numbers lose
    precision above 2⁵³ in many readers)."""
    return f"{int(h) & _MASK:016x}"


def checksum_c_source(fn_name: str) -> str:
    """C of ``unsigned long long fn_name(const double* v, long long n)``: :func:`params_checksum`
    of the ``n`` doubles at ``v`` (bytes taken least significant first from the double's bit
    pattern: the little-endian bytes on any host whose doubles are IEEE-754). Needs
    ``<string.h>`` (memcpy). ``v`` may be NULL only for ``n`` = 0."""
    if not fn_name.isidentifier() or not fn_name.isascii():
        raise ValueError(f"checksum_c_source: {fn_name!r} is not a C identifier")
    return f"""\
unsigned long long {fn_name}(const double* v, long long n) {{
  unsigned long long h = 0x{FNV_OFFSET:016x}ULL, u;
  long long k;
  int b;
  for (k = 0; k < n; ++k) {{
    memcpy(&u, v + k, sizeof u);
    for (b = 0; b < 8; ++b) {{ h ^= (u >> (8 * b)) & 0xffULL; h *= 0x{FNV_PRIME:x}ULL; }}
  }}
  return h;
}}
"""
