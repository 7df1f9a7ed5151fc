"""Layer 3, the DS as symbolic CasADi Functions: factories only, no compiling, no buffers.

* ``projection`` — what the closest-point projection needs of a manifold (``ProjectionManifold``,
  the per-manifold adapters, ``register_projection``);
* ``ds_graph`` — the parameter layout, the projection, the field, the step of one curve;
* ``rollout`` — the warm-started rollout's per-step Functions and its C loop's text;
* ``multi_graph`` — several curves' field as one graph (the weight rule);
* ``multi_rollout`` — the warm-started multi-curve loop's Functions and C text.
"""
