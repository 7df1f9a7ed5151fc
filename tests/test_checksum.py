"""params_checksum (cdsm_casadi.core.checksum): FNV-1a 64 over the float64 little-endian bytes.

Oracles: FNV-1a's published test vectors (through an independent byte-wise implementation
here), ``struct.pack('<d')`` for the bytes, and the generated C function compiled on its own.
"""
from __future__ import annotations

import ctypes
import shutil
import struct

import numpy as np
import pytest

from cdsm_casadi.core.checksum import FNV_OFFSET, checksum_c_source, checksum_hex, params_checksum


def _fnv1a64(data: bytes) -> int:
    h = 0xCBF29CE484222325
    for b in data:
        h = ((h ^ b) * 0x100000001B3) % 2 ** 64
    return h


def test_the_oracle_is_fnv1a64():
    # published FNV-1a 64-bit vectors (Fowler, Noll, Vo: "FNV test vectors")
    assert _fnv1a64(b"") == 0xCBF29CE484222325
    assert _fnv1a64(b"a") == 0xAF63DC4C8601EC8C
    assert _fnv1a64(b"foobar") == 0x85944171F73967E8


VECTORS = [[], [1.0], [0.0], [-0.0], [1.0, 2.0, 3.0], [np.nan], [np.inf, -np.inf], [5e-324, 1.7976931348623157e308],
           np.random.default_rng(0).normal(size=1000).tolist()]


@pytest.mark.parametrize("v", VECTORS, ids=lambda v: f"n{len(v)}")
def test_python_is_fnv_of_the_little_endian_bytes(v):
    assert params_checksum(v) == _fnv1a64(struct.pack(f"<{len(v)}d", *v))
    assert params_checksum(np.asarray(v, dtype=">f8")) == params_checksum(v)    # values, not the array's byte order


def test_properties():
    assert params_checksum([]) == FNV_OFFSET
    assert params_checksum([0.0]) != params_checksum([-0.0])           # bytes, not values
    P = np.linspace(0.0, 1.0, 50)
    Q = P.copy()
    Q[17] = np.nextafter(Q[17], 2.0)                                    # one bit
    assert params_checksum(P) != params_checksum(Q)
    assert params_checksum(P) != params_checksum(P[::-1])               # order matters
    assert checksum_hex(params_checksum(P)) == f"{params_checksum(P):016x}" and len(checksum_hex(1)) == 16
    with pytest.raises(ValueError, match="array of numbers"):
        params_checksum(["a"])
    with pytest.raises(ValueError, match="C identifier"):
        checksum_c_source("not a name")


def test_generated_c_equals_python(tmp_path):
    from cdsm_casadi.core.codegen_util import compile_c
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    src = tmp_path / "sum.c"
    src.write_text("#include <string.h>\n" + checksum_c_source("t_checksum"))
    lib = ctypes.CDLL(str(compile_c(src, tmp_path / "libsum.so", flags=("-O2",), werror=True)))
    fn = lib.t_checksum
    fn.restype, fn.argtypes = ctypes.c_ulonglong, [ctypes.c_void_p, ctypes.c_longlong]
    for v in VECTORS:
        a = np.ascontiguousarray(v, dtype=float)
        assert fn(a.ctypes.data if a.size else None, a.size) == params_checksum(a)
