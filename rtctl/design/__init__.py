"""Offline design: the physical limit (trajectory optimisation), the tuner's searches,
chains of certified laws, certificates and ``rtctl tune`` end to end (sympy, scipy and
casadi allowed here)."""
