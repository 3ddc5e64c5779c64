"""Problem records the options that define the objective, resolved once."""

import numpy as np
import pytest

from posegraph_lesson import synthetic
from posegraph_lesson.optimize.problem import Problem, default_anchors


def test_build_resolves_defaults():
    g, _ = synthetic.lesson_arc()
    p = Problem.build(g)
    assert p.anchors.tolist() == [0] and p.init_name == "file" and p.error == "lesson"
    np.testing.assert_array_equal(p.initial_poses, g.poses)
    q = p.with_options(error="logmap")
    assert q.error == "logmap" and p.error == "lesson"
    assert q.options() == {"error": "logmap", "gauge": "anchor", "anchor": 0, "prior_info": None,
                           "update": "additive", "kernel": None, "kernel_scale": None, "robust_edges": "loop_closures"}
    r = Problem.build(g, kernel="dcs", kernel_scale=2.0)
    assert (r.kernel, r.kernel_scale, r.robust_edges) == ("dcs", 2.0, "loop_closures")


def test_given_poses_and_bad_options():
    g, _ = synthetic.lesson_arc()
    p = Problem.build(g, poses=g.poses + 0.1)
    assert p.init_name == "given"
    with pytest.raises(ValueError, match="unknown error"):
        Problem.build(g, error="wrong")
    with pytest.raises(ValueError, match="outside"):
        default_anchors(g, g.n_poses)
    with pytest.raises(ValueError, match="shape"):
        Problem.build(g, poses=np.zeros((2, 3)))
