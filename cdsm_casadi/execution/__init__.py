"""Layer 4, execution: the symbolic DS (layer 3) compiled, in process or as C for deployment.

Two siblings that consume layer 3's public factories and never import each other:

* in process — ``runtime`` (one curve: compiled functions, buffers, the rollout driver),
  ``multi_runtime`` (several curves);
* C generation — ``codegen`` (``NAME.h``/``.c``/``.so`` and the manifest of one curve),
  ``multi_codegen`` (several curves).
"""
