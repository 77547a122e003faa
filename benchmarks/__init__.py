"""Benchmarks: solver against solver, QP against analytic, the service and the sim.

``coopload bench solvers|compare|api|sim`` (see benchmarks/cli.py) regenerate
the tables and plots in results/. The problem family (benchmarks/family.py) is
seeded and saved to a JSON file so other tools can run the same problems.
"""
