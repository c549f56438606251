"""The model layer: the paper's plant and equations, and the numerical forms beyond it.

``plant`` (ZOH sampling (5)), ``regulator`` (the paper's equations (6)-(24), one function per equation group),
``metric_projection`` (L in the ``P_k^-1`` metric), ``rls_ud`` (Bierman's U-D form of (18)), ``config``
(``RegulatorConfig``) and ``paper`` (the Section 4 example and the defaults the paper leaves open). Imports
only ``jaxdelay.options`` and the private helpers below it.
"""
