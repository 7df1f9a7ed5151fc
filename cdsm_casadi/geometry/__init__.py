"""Layer 1, geometry: the spaces and their maps, nothing of curves or the DS.

* ``manifolds`` — ``Euclidean``, ``Sphere``, ``SO3``, ``SE3``, ``SPD``: exp, log, dist,
  transport, … (base point first), maps only;
* ``linalg`` — differentiable, code-generable Cholesky / expm / logm / sqrtm for SPD(n ≤ 6).
"""
