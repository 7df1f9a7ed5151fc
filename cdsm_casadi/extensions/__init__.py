"""Layer 6, extensions: the user objects, on the public interfaces of the layers below.

* ``ds`` — ``CurveDS`` (``ds(x)``, ``evaluate``, ``rollout``, ``generate``);
* ``damping`` — variable damping: phase covariances, SPD curves, ``VariableDampingDS``;
* ``fallback`` — what the evaluators need of CasADi (``CasadiEvaluator``, ``multi_parameters``);
* ``grouping`` — ``group_demos`` and the far curves;
* ``multi`` — ``MultiCurveDS``, ``fit_curves``;
* ``tracking`` — ``TrackerGuard``, ``TwistBlend``: camera keypoints guarded for the online curve;
* ``budget`` — ``VelocityBudget``: the energy budget of a velocity-controlled robot near a person.
"""
