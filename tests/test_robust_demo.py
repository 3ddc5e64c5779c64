"""Tests of posegraph_lesson.teach.robust_demo: the outliers widget's callback and builder."""

from __future__ import annotations

import math

import matplotlib.pyplot as plt
import numpy as np
import pytest

from posegraph_lesson import robust_demo


def test_least_squares_folds_and_dcs_recovers(capsys):
    ls = robust_demo.outliers_demo(20, "none")
    dcs = robust_demo.outliers_demo(20, "dcs")
    assert ls["rms"] > 1.0 and math.isnan(ls["precision"])
    assert dcs["rms"] < 0.01 and dcs["precision"] == dcs["recall"] == 1.0
    assert "RMS" in capsys.readouterr().out
    plt.close("all")


def test_no_outliers_is_the_optimum():
    out = robust_demo.outliers_demo(0, "dcs")
    assert out["rms"] < 1e-4 and out["recall"] == 1.0
    plt.close("all")


def test_a_scale_below_the_noise_turns_good_closures_off():
    """This world's information is the true noise's: Phi = 1 is below most inliers' chi2."""
    out = robust_demo.outliers_demo(20, "dcs", 0.0)
    assert out["precision"] < 0.5 and out["recall"] == 1.0
    plt.close("all")


def test_widget_sliders_drive_the_callback():
    w = robust_demo.outliers_widget()
    names = {c.description for c in w.children[:-1]}
    assert names == {"outliers", "kernel", "log10 scale"}
    assert w.result["rms"] < 0.01
    slider = next(c for c in w.children if c.description == "kernel")
    slider.value = "none"
    assert w.result["rms"] > 1.0
    plt.close("all")


def test_bad_kernel():
    with pytest.raises(ValueError, match="unknown kernel"):
        robust_demo.outliers_demo(3, "l1")
    assert np.isfinite(robust_demo.outliers_demo(3, "huber", 0.5)["rms"])
    plt.close("all")
