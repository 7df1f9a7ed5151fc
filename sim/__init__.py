"""Robot side of cdsm-casadi: the Franka Panda dressing simulation (Pinocchio, meshcat).

Needs the ``sim`` extra: ``pip install -e ".[sim]"``.
"""
