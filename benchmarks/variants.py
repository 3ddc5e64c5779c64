"""Harder copies of a map: extra noise on every heading measurement, seeded (M3500 with 0.1/0.2/0.3 rad).

This is how the public M3500a/b/c files were made from M3500: each edge's ``dtheta`` gets Gaussian
noise of standard deviation ``sigma`` (rad), its angle variance grows by ``sigma^2`` (the
information matrix is that of the new covariance), and the initial guess is the odometry composed
from the noisier edges. Nothing is written to disk.
"""

from __future__ import annotations

import numpy as np

from posegraph_lesson import datasets, se2
from posegraph_lesson.core.graph import PoseGraph
from posegraph_lesson.optimize.initial import initial_guess

#: The variants the benchmark runs: name -> (base map, heading noise in rad, seed).
VARIANTS = {"m3500_h010": ("m3500", 0.1, 10), "m3500_h020": ("m3500", 0.2, 20), "m3500_h030": ("m3500", 0.3, 30)}


def with_heading_noise(graph: PoseGraph, sigma: float, seed: int) -> PoseGraph:
    """A copy of ``graph`` with N(0, sigma^2) added to every heading measurement and its information updated.

    Parameters
    ----------
    graph : PoseGraph
    sigma : float
        Standard deviation of the added heading noise, rad (>= 0).
    seed : int
        Seed of the noise (NumPy's default generator).

    Returns
    -------
    PoseGraph
        Same poses and edges; ``z[:, 2]`` noisier (wrapped to (-pi, pi]), ``info = inv(inv(info) + sigma^2 e3 e3^T)``,
        and the initial guess composed along the odometry chain (a spanning tree where the chain is broken).
    """
    if not sigma >= 0.0:
        raise ValueError(f"sigma must be >= 0, got {sigma}")
    rng = np.random.default_rng(seed)
    out = graph.copy()
    out.z = graph.z.copy()
    out.z[:, 2] = se2.wrap(graph.z[:, 2] + rng.normal(0.0, sigma, graph.n_edges))
    cov = np.linalg.inv(graph.info)
    cov[:, 2, 2] += sigma * sigma
    info = np.linalg.inv(cov)
    out.info = 0.5 * (info + np.swapaxes(info, 1, 2))
    try:
        out.poses = initial_guess(out, "odometry")
    except ValueError:  # a broken chain: compose along a tree instead
        out.poses = initial_guess(out, "spanning_tree")
    out.name = f"{graph.name or 'graph'} + heading noise {sigma:g} rad (seed {seed})"
    return out


def load_variant(name: str) -> PoseGraph:
    """One of :data:`VARIANTS` by name (the base map is loaded with :func:`posegraph_lesson.core.datasets.load`)."""
    base, sigma, seed = VARIANTS[name]
    return with_heading_noise(datasets.load(base), sigma, seed)
