"""Robot side of cdsm-casadi: the Franka Panda dressing simulation (Pinocchio, meshcat), and the
mobile manipulator (Kinova on a planar base, velocity QP: ``sim/mobile*.py``).

Needs the ``sim`` extra: ``pip install -e ".[sim]"``.

Layer 7 (front ends), installed as ``cdsm_casadi.sim``.
"""
