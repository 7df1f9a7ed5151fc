"""Layer 0, the foundation: what every layer above uses, knowing nothing of curves or the DS.

* ``_ops`` — one formula for numpy and CasADi, chosen by the input type; the Taylor-safe helper;
* ``_layout`` — flat column layouts, point checks, rollout arguments, the manifests' shared
  facts, the one table of the generated C's return codes (numpy only: the ctypes evaluators
  import it);
* ``_io`` — atomic files and checked loads (standard library only);
* ``messages`` — values in messages as plain numbers (``show``; standard library only);
* ``progress`` — the progress lines of slow steps (``progress=True`` / a callable: ``Steps``,
  ``progress_sink``);
* ``codegen_util`` — find and run the C compiler;
* ``_build`` — compile CasADi Functions once, cache them on disk, buffered calls;
* ``checksum`` — sha256 of files, the CRC-32 of a parameter vector P (the one checksum of the
  project: single- and multi-curve evaluators, skills), the parameter file format, and the C
  functions that check P (``NAME_crc32``, ``NAME_params_checksum``, ``NAME_check_params``,
  ``NAME_read_params``; their return codes in ``_layout.RETURN_CODES``);
* ``debris`` — owner tags in temporary names, and removing what a dead run left.
"""
