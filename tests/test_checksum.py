"""The project's one checksum (cdsm_casadi.core.checksum): CRC-32 over the float64 little-endian
bytes, in Python and as the generated C that the single- and the multi-curve libraries share;
and the one table of return codes (cdsm_casadi.core._layout.RETURN_CODES).

Oracles: CRC-32's published check value and ``binascii.crc32`` (an implementation independent
of zlib's Python binding) over ``struct.pack('<d')`` bytes, and the generated C compiled on its
own (here, without a fit: the generator's functions are independent of P).
"""
from __future__ import annotations

import binascii
import ctypes
import shutil
import struct

import numpy as np
import pytest

from cdsm_casadi.core._layout import CALL_CODES, PARAMS_CODES as LAYOUT_PARAMS_CODES, POINT_CODES, RETURN_CODES
from cdsm_casadi.core.checksum import (CHECKSUM_ALGORITHM, PARAMS_CODES, params_c_header, params_c_source, params_crc32,
                                       params_crc32_hex, params_text)


def test_the_oracle_is_crc32():
    assert binascii.crc32(b"123456789") == 0xCBF43926       # CRC-32/ISO-HDLC check value
    assert binascii.crc32(b"") == 0


VECTORS = [[], [1.0], [0.0], [-0.0], [1.0, 2.0, 3.0], [np.nan], [np.inf, -np.inf], [5e-324, 1.7976931348623157e308],
           np.random.default_rng(0).normal(size=1000).tolist()]


@pytest.mark.parametrize("v", VECTORS, ids=lambda v: f"n{len(v)}")
def test_python_is_crc32_of_the_little_endian_bytes(v):
    assert params_crc32(v) == binascii.crc32(struct.pack(f"<{len(v)}d", *v))
    assert params_crc32(np.asarray(v, dtype=">f8")) == params_crc32(v)    # values, not the array's byte order


def test_properties():
    assert params_crc32([]) == 0 and CHECKSUM_ALGORITHM == "crc32"
    assert params_crc32([0.0]) != params_crc32([-0.0])           # bytes, not values
    P = np.linspace(0.0, 1.0, 50)
    Q = P.copy()
    Q[17] = np.nextafter(Q[17], 2.0)                              # one bit
    assert params_crc32(P) != params_crc32(Q)
    assert params_crc32(P) != params_crc32(P[::-1])               # order matters
    assert params_crc32_hex(P) == f"0x{params_crc32(P):08x}" and len(params_crc32_hex([1.0])) == 10


def test_one_table_of_return_codes():
    """Point codes 0–5, the multi-curve checked calls' 6–8, the parameter checks' 16–18: one
    table, no code twice, the checksum module's PARAMS_CODES the table's own."""
    assert PARAMS_CODES is LAYOUT_PARAMS_CODES
    assert RETURN_CODES == {**POINT_CODES, **CALL_CODES, **PARAMS_CODES}
    assert len(set(RETURN_CODES.values())) == len(RETURN_CODES)
    assert sorted(POINT_CODES.values()) == list(range(6))
    assert CALL_CODES == {"BAD_ARGUMENT": 6, "OUTPUT_NONFINITE": 7, "STEP_OFF_MANIFOLD": 8}
    assert PARAMS_CODES == {"PARAMS_UNREADABLE": 16, "PARAMS_MALFORMED": 17, "PARAMS_MISMATCH": 18}


_HARNESS = """\
#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>
#define T_OK 0
static long long t_n = 0;
void t_set_size(long long n) { t_n = n; }
"""


def test_generated_c_equals_python(tmp_path):
    """The shared generator's C on its own: NAME_crc32 of any n doubles, NAME_params_checksum
    and NAME_check_params of a P of the runtime size, NAME_read_params of params_text's file."""
    from cdsm_casadi.core.codegen_util import compile_c
    if shutil.which("gcc") is None:
        pytest.skip("no gcc")
    src = tmp_path / "sum.c"
    src.write_text(_HARNESS + params_c_header("t") + params_c_source("t", "t_n"))
    lib = ctypes.CDLL(str(compile_c(src, tmp_path / "libsum.so", flags=("-O2",), werror=True)))
    crc, full, check, read = lib.t_crc32, lib.t_params_checksum, lib.t_check_params, lib.t_read_params
    crc.restype, crc.argtypes = ctypes.c_uint32, [ctypes.c_void_p, ctypes.c_longlong]
    full.restype, full.argtypes = ctypes.c_uint32, [ctypes.c_void_p]
    check.restype, check.argtypes = ctypes.c_int, [ctypes.c_void_p, ctypes.c_uint32]
    read.restype, read.argtypes = ctypes.c_int, [ctypes.c_char_p, ctypes.c_void_p]
    lib.t_set_size.argtypes = [ctypes.c_longlong]
    for v in VECTORS:
        a = np.ascontiguousarray(v, dtype=float)
        ptr = a.ctypes.data if a.size else None
        assert crc(ptr, a.size) == params_crc32(a)
        lib.t_set_size(a.size)
        assert full(ptr) == params_crc32(a)
    P = np.random.default_rng(1).normal(size=37)
    lib.t_set_size(P.size)
    assert check(P.ctypes.data, params_crc32(P)) == 0
    assert check(P.ctypes.data, params_crc32(P) ^ 1) == PARAMS_CODES["PARAMS_MISMATCH"]
    bad = P.copy()
    bad[3] = np.nan
    assert check(bad.ctypes.data, params_crc32(P)) == PARAMS_CODES["PARAMS_MALFORMED"]
    f = tmp_path / "p.txt"
    f.write_text(params_text(P))
    Q = np.zeros_like(P)
    assert read(str(f).encode(), Q.ctypes.data) == 0 and np.array_equal(Q, P)
    assert read(str(tmp_path / "none.txt").encode(), Q.ctypes.data) == PARAMS_CODES["PARAMS_UNREADABLE"]
    lib.t_set_size(P.size + 1)                                    # the file has one number fewer
    Q = np.zeros(P.size + 1)
    assert read(str(f).encode(), Q.ctypes.data) == PARAMS_CODES["PARAMS_MALFORMED"]
