"""Layer 5, the evaluators: generated libraries through ctypes and numpy (no CasADi import).

* ``evaluator`` — ``load_evaluator`` for one curve's library; its fallback registry, through
  which whatever needs CasADi is reached (``cdsm_casadi.extensions.fallback``), not imported;
* ``multi_evaluator`` — ``MultiEvaluator`` (and ``MultiDriver``, the warm loop's ctypes call)
  for several curves.
"""
