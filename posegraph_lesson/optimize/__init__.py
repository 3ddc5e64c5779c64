"""Nonlinear least squares on a pose graph: the problem and its options (problem), the residuals, Jacobians and
normal equations (linearize), the sparse factorizations (linalg), the gauge and its priors (gauge), the cost
with robust weights as the solvers see it (objective, robust), the stopping rules (stopping), the one iteration
loop (engine) and what it returns (result), the step rules of Gauss-Newton and Levenberg-Marquardt (solvers) and
of Powell's dogleg (trust_region), the initial guesses (initial) and the best of several runs (auto). It builds
on core only.
"""
