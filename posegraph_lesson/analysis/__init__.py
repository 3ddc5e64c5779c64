"""What a solution tells and how it is reused: marginal covariances (covariance), checks of a graph and a
result (diagnostics), the square-root information form and QR (sqrt_information), the Schur complement and a
sliding window (marginalization), the incremental smoother (incremental), and the same problems solved by
GTSAM and g2o for comparison (peers). It builds on core and optimize.
"""
