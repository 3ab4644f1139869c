"""Deployment helpers: the simulated robot / expert teleoperator core behind ``--robot.type=vpwem_sim`` and
``--teleop.type=vpwem_expert`` (the two plugin distributions in ``plugins/``)."""
