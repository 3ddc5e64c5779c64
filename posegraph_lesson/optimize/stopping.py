"""When an iterative least-squares solver stops: the lesson's criteria and a rate rule, in one place.

The iteration loop of every solver (:mod:`posegraph_lesson.optimize.engine`) asks one :class:`StoppingTest`
after each step it keeps (and, for a rejected step, only whether the step was already negligible):

* ``"step"``: ``||dx|| < step_tol`` (the lesson's small-step test);
* ``"cost"``: ``|F_k - F_k+1| / F_k < cost_tol`` (the lesson's small-decrease test);
* ``"rate"``: two consecutive undamped steps, each decreasing F as the quadratic model predicted,
  show a rate at which the decrease still to come, :func:`remaining_decrease`, is below ``rate_tol``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def remaining_decrease(previous: float, current: float) -> float:
    """Estimated relative decrease still to come after two Gauss-Newton steps, ``d_k^2 / (d_{k-1} - d_k)``.

    ``previous`` and ``current`` are the relative decreases ``d = (F_k - F_{k+1}) / F_k`` of two
    consecutive accepted undamped steps. If the decreases shrink geometrically with ratio
    ``c = d_k / d_{k-1}`` (Gauss-Newton's linear rate on a problem with residuals; faster than that
    is quadratic convergence, for which this overestimates), the decreases still to come add up to
    ``d_k c / (1 - c)``. Returns ``inf`` when the decreases do not shrink or one is unknown (inf).
    """
    if not (0.0 <= current < previous < np.inf):
        return np.inf
    return current * current / (previous - current)


def well_modelled(rho: float) -> bool:
    """True when the quadratic model predicted the decrease (gain ratio ``rho`` in [0.5, 1.5]).

    Only such steps say how far the minimum is, so only they feed the rate rule.
    """
    return 0.5 <= rho <= 1.5


@dataclass
class StoppingTest:
    """The stopping criteria shared by all solvers, with the state the rate rule carries between steps.

    Parameters
    ----------
    step_tol : float
        Stop when ``||dx|| < step_tol``.
    cost_tol : float
        Stop when ``|F_k - F_{k+1}| / F_k < cost_tol``.
    rate_tol : float
        Stop when :func:`remaining_decrease` of two consecutive well-modelled undamped steps is
        below ``rate_tol`` (relative to F); ``0`` turns the rule off.
    """

    step_tol: float = 1e-8
    cost_tol: float = 1e-12
    rate_tol: float = 1e-10
    #: Relative decrease of the previous well-modelled undamped step (inf when there was none).
    last_decrease: float = field(default=np.inf, init=False)

    def small_step(self, step: float) -> bool:
        """The lesson's step test, ``||dx|| < step_tol``."""
        return step < self.step_tol

    def after_accepted(self, step: float, F_old: float, F_new: float, rho: float, undamped: bool) -> str | None:
        """The stop reason after a kept step from F_old to F_new (None: go on).

        Parameters
        ----------
        step : float
            ``||dx||`` of the step.
        F_old, F_new : float
            F before and after it.
        rho : float
            Its gain ratio (actual over predicted decrease).
        undamped : bool
            True for a Gauss-Newton step: only those feed the rate rule (a damped step's decrease
            says nothing about how far the minimum is).
        """
        if self.small_step(step):
            return "step"
        if F_old <= 0.0 or abs(F_old - F_new) <= self.cost_tol * F_old:
            return "cost"
        decrease = (F_old - F_new) / F_old if undamped and well_modelled(rho) else np.inf
        if remaining_decrease(self.last_decrease, decrease) < self.rate_tol:
            return "rate"
        self.last_decrease = decrease
        return None
