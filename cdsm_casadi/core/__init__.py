"""Layer 0, the foundation: what every layer above uses, knowing nothing of curves or the DS.

* ``_ops`` — one formula for numpy and CasADi, chosen by the input type; the Taylor-safe helper;
* ``_layout`` — flat column layouts, point checks, rollout arguments, the manifests' shared
  facts (numpy only: the ctypes evaluators import it);
* ``_io`` — atomic files and checked loads (standard library only);
* ``messages`` — values in messages as plain numbers (``show``; standard library only);
* ``codegen_util`` — find and run the C compiler;
* ``_build`` — compile CasADi Functions once, cache them on disk, buffered calls;
* ``checksum`` — sha256 of files, the CRC-32 of a parameter vector P, the parameter file format,
  and the C functions that check P (``NAME_params_checksum``, ``NAME_check_params``,
  ``NAME_read_params``);
* ``debris`` — owner tags in temporary names, and removing what a dead run left.
"""
