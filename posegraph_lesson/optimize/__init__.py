"""Nonlinear least squares on a pose graph: the problem and its options (problem), the residuals, Jacobians and
normal equations (linearize), the sparse factorizations (linalg), the gauge and its priors (gauge), the cost
with robust weights as the solvers see it (objective, robust), the stopping rules (stopping), Gauss-Newton and
Levenberg-Marquardt (solvers), Powell's dogleg (trust_region), the initial guesses (initial) and the best of
several runs (auto). It builds on core only.
"""
