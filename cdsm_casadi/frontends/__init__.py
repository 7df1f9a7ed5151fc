"""Layer 7, front ends: what a user runs, on everything below.

``skill`` (``cdsm fit`` → a skill folder), ``recordings`` (demos from files), ``report``
(``report.html``), ``cli`` (the ``cdsm`` command), ``datasets``, ``plotting``, ``bench`` (the
benchmarks); outside this folder, ``cdsm_casadi.sim`` (the robot side) and the runnable scripts
of ``cdsm_casadi.problems``.
"""
