"""Closed-loop simulation offline (the rig's own compiled estimator and kernel) and what is
judged by it: scenarios, recovery along a direction, 2-D regions, why a run failed, and
the ``rtctl sim`` command."""
