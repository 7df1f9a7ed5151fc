"""Manifolds and Lie groups: symbolic and numeric maps with one argument order.

Layer 1 (geometry): the maps, and the projection protocol the DS layer (:mod:`cdsm_casadi.ds_graph`) calls.
"""
from .base import LieGroup, Manifold
from .euclidean import Euclidean
from .lie import SE3, SO3
from .spd import SPD
from .sphere import Sphere

__all__ = ["Manifold", "LieGroup", "Euclidean", "Sphere", "SO3", "SE3", "SPD"]
