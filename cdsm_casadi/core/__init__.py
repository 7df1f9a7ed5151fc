"""Layer 0, the foundation: what every layer above uses, knowing nothing of curves or the DS.

* ``_ops`` — one formula for numpy and CasADi, chosen by the input type; the Taylor-safe helper;
* ``_layout`` — flat column layouts, point checks, rollout arguments, the manifests' shared
  facts (numpy only: the ctypes evaluators import it);
* ``_io`` — atomic files and checked loads (standard library only);
* ``checksum`` — ``params_checksum`` (FNV-1a 64 of a parameter vector) and its generated C;
* ``progress`` — the progress lines of slow steps (``progress=True`` / a callable);
* ``codegen_util`` — find and run the C compiler;
* ``_build`` — compile CasADi Functions once, cache them on disk, buffered calls.
"""
