"""claim() prints the value at the precision asked and raises when the statement does not hold."""

import numpy as np
import pytest

from posegraph_lesson.teach.claims import ClaimError, claim


def test_claim_prints_value_and_condition(capsys):
    assert claim("Jacobian matches", 3.1234e-10, below=1e-8) == pytest.approx(3.1234e-10)
    assert capsys.readouterr().out == "[ok] Jacobian matches: 3.12e-10 (below 1e-08)\n"


def test_claim_bound_only_hides_round_off(capsys):
    claim("difference", 2.3e-15, below=1e-12, show="bound")
    assert capsys.readouterr().out == "[ok] difference: below 1e-12\n"


def test_claim_equals_with_tolerance(capsys):
    claim("F", 137.91295123, equals=137.912951, rtol=1e-8, digits=9)
    assert "137.912951" in capsys.readouterr().out
    with pytest.raises(ClaimError, match="is not"):
        claim("F", 137.92, equals=137.912951, rtol=1e-8)


@pytest.mark.parametrize("kwargs", [{"below": 1.0}, {"above": 3.0}, {"equals": 2.0}])
def test_claim_fails_loudly(kwargs):
    with pytest.raises(ClaimError):
        claim("value", 2.5, **kwargs)


def test_claim_reduces_arrays_and_rejects_nan():
    assert claim("largest entry", np.array([-4.0, 1.0]), below=5) == 4.0
    with pytest.raises(ClaimError):
        claim("nan", float("nan"), below=1.0)
    with pytest.raises(ClaimError):
        claim("false", False)
