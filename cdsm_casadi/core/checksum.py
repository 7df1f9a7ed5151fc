"""Checksums of files and of parameter vectors, the parameter file format, and their C twins.

Two checks with two purposes:

* :func:`file_sha256`: the sha256 of a file's bytes (hex). A skill's ``skill.json`` lists every
  file of the folder with it, and every load compares (a file edited or corrupted after the fit).
* :func:`params_crc32`: the checksum of a parameter vector P that a C program can compute itself,
  defined exactly as

      CRC-32 (IEEE 802.3 / zlib: reflected polynomial 0xEDB88320, initial value 0xFFFFFFFF,
      final XOR 0xFFFFFFFF; ``zlib.crc32``) of the 8·n bytes of P's doubles, each as its
      little-endian IEEE-754 binary64 bytes, P[0] first.

  It protects the *numbers* a C program reads (a digit edited, a line lost, ``abc`` in place of
  a number), not against someone who means harm (that is what sha256 in skill.json is for, and
  only as far as skill.json itself is trusted). ``-0.0`` and ``0.0`` differ (their bytes do).

The parameter file (``NAME_params.txt`` of a skill, :func:`params_text`): one number per line,
``repr`` of each double (shortest text that reads back to the same double, in C with ``strtod``
/ ``fscanf("%lf")`` as in Python), then one trailer line::

    # cdsm-params n=<number of values> crc32=0x<8 lowercase hex digits>

A reader that reads exactly n numbers and stops (the C loop of docs/deploy.md before this line existed)
is unaffected; ``numpy.loadtxt`` skips the line as a comment.

C: :func:`params_c_header` and :func:`params_c_source` give a generated library (the single
curve's and the multi-curve's alike) the functions ``NAME_crc32`` (the same CRC-32 of any n
doubles: the multi-curve library checks its H and C with it), ``NAME_params_checksum``,
``NAME_check_params`` and ``NAME_read_params`` and their return codes (:data:`PARAMS_CODES`, in
the one table of :data:`cdsm_casadi.core._layout.RETURN_CODES`), all independent of P itself, so
a single-curve library compiled once serves every curve (the compile cache keys on the
sources); the expected value travels with the data (the trailer line, the manifest's
``params_crc32``) or, for a program that pins one fit at compile time, in a macro
``NAME_PARAMS_CRC32`` (the single curve's per-fit header :func:`params_h_text`; the multi-curve
library's own header, beside ``NAME_H_CRC32`` and ``NAME_C_CRC32``).

Layer 0 (foundation): the standard library and numpy only (and ``_io``, ``_layout``, ``messages``).
"""
from __future__ import annotations

import hashlib
import re
import zlib

import numpy as np

from ._io import CurveFileError
from ._layout import PARAMS_CODES
from .messages import show

__all__ = ["CHECKSUM_ALGORITHM", "PARAMS_CODES", "file_sha256", "params_crc32", "params_crc32_hex", "params_text",
           "parse_params_text", "params_h_text", "params_c_header", "params_c_source"]

#: the name manifests may give the algorithm of their ``*_crc32`` fields
CHECKSUM_ALGORITHM = "crc32"
# PARAMS_CODES (the return codes of NAME_check_params / NAME_read_params): defined in
# cdsm_casadi.core._layout beside every other return code of the generated C (RETURN_CODES)

_TRAILER = re.compile(r"# cdsm-params n=(\d+) crc32=0x([0-9a-f]{8})")
#: one decimal number as C's strtod reads it and Python's float writes it (no '_', no nan/inf)
_NUMBER = re.compile(r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")


def file_sha256(path) -> str:
    """sha256 of the file's bytes, 64 lowercase hex digits."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _le_bytes(P) -> bytes:
    v = np.asarray(P, dtype=float).ravel()
    return v.astype("<f8", copy=False).tobytes()


def params_crc32(P) -> int:
    """The CRC-32 of P's doubles (see the module docstring for the exact definition), 0 ≤ c < 2³²."""
    return zlib.crc32(_le_bytes(P)) & 0xFFFFFFFF


def params_crc32_hex(P) -> str:
    """:func:`params_crc32` as ``0x`` and 8 lowercase hex digits (the manifest's ``params_crc32``)."""
    return f"0x{params_crc32(P):08x}"


def params_text(P) -> str:
    """The parameter file's text: ``repr`` of each double on its own line, then the trailer line."""
    v = np.asarray(P, dtype=float).ravel()
    if not np.all(np.isfinite(v)):
        raise ValueError("params_text: the parameters have non-finite entries")
    return "".join(f"{x!r}\n" for x in v.tolist()) + f"# cdsm-params n={v.size} crc32={params_crc32_hex(v)}\n"


def parse_params_text(text: str, src, size: int | None = None) -> np.ndarray:
    """The parameters of a parameter file's ``text``, checked as strictly as the generated
    ``NAME_read_params`` reads them: one finite decimal number per line, then the trailer line
    (its count equal to the numbers' and to ``size`` when given, its CRC-32 equal to theirs).
    Raises :class:`~cdsm_casadi.core._io.CurveFileError` naming ``src`` and the line."""
    lines = text.split("\n")
    if lines and lines[-1] == "":
        lines.pop()
    if not lines or not lines[-1].startswith("#"):
        raise CurveFileError(f"{src}: no trailer line '# cdsm-params n=... crc32=0x...' at the end "
                             f"(truncated, or written by an older version)", src)
    m = _TRAILER.fullmatch(lines[-1].rstrip("\r"))
    if m is None:
        raise CurveFileError(f"{src} line {len(lines)}: {show(lines[-1][:60])} is not the trailer "
                             f"'# cdsm-params n=<count> crc32=0x<8 hex digits>'", src)
    vals = []
    for i, line in enumerate(lines[:-1]):
        s = line.strip()
        if not _NUMBER.fullmatch(s):
            raise CurveFileError(f"{src} line {i + 1}: {show(s[:40])} is not a number", src)
        vals.append(float(s))
    v = np.array(vals, dtype=float)
    if not np.all(np.isfinite(v)):
        bad = int(np.flatnonzero(~np.isfinite(v))[0])
        raise CurveFileError(f"{src} line {bad + 1}: {show(lines[bad].strip()[:40])} is not a finite double", src)
    n = int(m.group(1))
    if n != v.size:
        raise CurveFileError(f"{src}: {v.size} numbers, its trailer says n={n}", src)
    if size is not None and v.size != size:
        raise CurveFileError(f"{src}: {v.size} numbers, expected {size} (the evaluator's param_size)", src)
    got = params_crc32_hex(v)
    if got != f"0x{m.group(2)}":
        raise CurveFileError(f"{src}: the numbers' CRC-32 is {got}, its trailer says 0x{m.group(2)}: a number "
                             f"was changed", src)
    return v


def params_h_text(name: str, P) -> str:
    """A small per-fit C header ``NAME_params.h``: ``NAME_PARAMS_SIZE`` and ``NAME_PARAMS_CRC32``
    (the expected :func:`params_crc32` of this P), for a program that pins one fit at compile time
    (``NAME_check_params(P, NAME_PARAMS_CRC32)``); a program that reads whichever fit is deployed
    uses ``NAME_read_params`` (the parameter file's own trailer) instead."""
    v = np.asarray(P, dtype=float).ravel()
    N = name.upper()
    return (f"/* {name}_params.h: written with {name}_params.txt by cdsm fit -- what this fit's P is.\n"
            f" * {N}_PARAMS_CRC32: CRC-32 (zlib's) of the {v.size} doubles' little-endian IEEE-754 bytes\n"
            f" * ({name}_params_checksum(P)); check a P with {name}_check_params(P, {N}_PARAMS_CRC32). */\n"
            f"#ifndef {N}_PARAMS_H\n#define {N}_PARAMS_H\n"
            f"#define {N}_PARAMS_SIZE {v.size}\n"
            f"#define {N}_PARAMS_CRC32 {params_crc32_hex(v)}u\n"
            f"#endif\n")


def params_c_header(name: str) -> str:
    """Declarations and return codes of the functions :func:`params_c_source` defines (for the
    library's header; it must include ``<stdint.h>``)."""
    N = name.upper()
    c = PARAMS_CODES
    return f"""
/* The parameters P: their checksum, CRC-32 (zlib's: reflected polynomial 0xEDB88320, initial value
 * and final XOR 0xFFFFFFFF) of the {name}_param_size() doubles, each as its 8 little-endian
 * IEEE-754 bytes, P[0] first (cdsm_casadi.core.checksum.params_crc32). */
#define {N}_PARAMS_UNREADABLE {c["PARAMS_UNREADABLE"]}   /* the file cannot be opened */
#define {N}_PARAMS_MALFORMED {c["PARAMS_MALFORMED"]}    /* not {name}_param_size() finite numbers, then '# cdsm-params n=.. crc32=0x..' */
#define {N}_PARAMS_MISMATCH {c["PARAMS_MISMATCH"]}     /* the numbers' CRC-32 differs from the expected one */
/* The same CRC-32 of the n doubles at v (v may be NULL only for n = 0). */
uint32_t {name}_crc32(const double* v, long long n);
uint32_t {name}_params_checksum(const double* P);
/* {N}_OK (0) if P is finite and its checksum is `expected`, else {N}_PARAMS_MALFORMED or {N}_PARAMS_MISMATCH. */
int {name}_check_params(const double* P, uint32_t expected);
/* Read {name}_param_size() numbers and the trailer line of a parameter file ({name}_params.txt)
 * into P and check them against the trailer's count and CRC-32: {N}_OK (0) or a code above. */
int {name}_read_params(const char* path, double* P);
"""


def params_c_source(name: str, size_expr: str) -> str:
    """C definitions of ``NAME_crc32``, ``NAME_params_checksum``, ``NAME_check_params`` and
    ``NAME_read_params`` (needs ``<math.h>``, ``<stdio.h>``, ``<stdint.h>``, ``<string.h>`` and
    ``NAME_OK``; the declarations are :func:`params_c_header`'s).
    ``size_expr``: a C expression for the number of doubles in P (e.g. ``NAME_param_size()``).
    Nothing in it depends on P's values."""
    N = name.upper()
    return f"""
uint32_t {name}_crc32(const double* v, long long n) {{
  uint32_t c = 0xFFFFFFFFu;
  long long i;
  int k, b;
  for (i = 0; i < n; ++i) {{
    uint64_t u;
    memcpy(&u, v + i, sizeof u);          /* the double's bits, then its bytes low to high */
    for (k = 0; k < 8; ++k) {{
      c ^= (uint32_t)((u >> (8 * k)) & 0xFFu);
      for (b = 0; b < 8; ++b) c = (c >> 1) ^ (0xEDB88320u & (0u - (c & 1u)));
    }}
  }}
  return c ^ 0xFFFFFFFFu;
}}

uint32_t {name}_params_checksum(const double* P) {{ return {name}_crc32(P, (long long)({size_expr})); }}

int {name}_check_params(const double* P, uint32_t expected) {{
  long long i, n = (long long)({size_expr});
  for (i = 0; i < n; ++i) if (!isfinite(P[i])) return {N}_PARAMS_MALFORMED;
  return {name}_crc32(P, n) == expected ? {N}_OK : {N}_PARAMS_MISMATCH;
}}

int {name}_read_params(const char* path, double* P) {{
  long long i, n = (long long)({size_expr});
  long long count = -1;
  unsigned int crc = 0;
  int c;
  FILE* fp = fopen(path, "r");
  if (!fp) return {N}_PARAMS_UNREADABLE;
  for (i = 0; i < n; ++i)
    if (fscanf(fp, "%lf", P + i) != 1) {{ fclose(fp); return {N}_PARAMS_MALFORMED; }}
  if (fscanf(fp, " # cdsm-params n=%lld crc32=0x%8x", &count, &crc) != 2 || count != n) {{
    fclose(fp); return {N}_PARAMS_MALFORMED;
  }}
  while ((c = fgetc(fp)) != EOF)          /* nothing but white space after the trailer */
    if (c != ' ' && c != '\\t' && c != '\\r' && c != '\\n') {{ fclose(fp); return {N}_PARAMS_MALFORMED; }}
  fclose(fp);
  return {name}_check_params(P, (uint32_t)crc);
}}
"""
