"""NLP factories (return the problem and its handles; solver options are separate) and the
runnable scripts that solve them.

Installed as ``cdsm_casadi.problems``. ``curve_fit`` and ``phase_fit`` are the curves layer's problem factories (layer 2); the ``fit_*`` scripts are front ends (layer 7).
"""
