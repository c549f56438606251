"""The paper's Section 4 example and the defaults chosen where the paper is silent, in one place."""

from __future__ import annotations

from jaxdelay.model.config import PAPER_THETA0_PHI, PAPER_THETA0_PSI, RegulatorConfig
from jaxdelay.model.plant import DiscretePlant

__all__ = [
    "CASES",
    "GAMMA1",
    "GAMMA2",
    "GAMMA_MIN",
    "K0",
    "P0",
    "PHI",
    "PHI_MIN",
    "THETA0_PHI",
    "THETA0_PSI",
    "X0",
    "config",
    "plant",
]

#: Plant (45): ``x[k+1] = 1.05 x[k] + 1.0 u[k-d] + 1.1 u[k-d-1]``: unstable (phi > 1) with a
#: sampled zero at -1.1, outside the unit circle.
PHI, GAMMA1, GAMMA2 = 1.05, 1.0, 1.1
#: Initial state of Section 4.
X0 = 2.0
#: Initial covariance of Section 4: ``P0 = 5 I``.
P0 = 5.0
#: Initial estimate of Section 4: ``theta_hat_0 = [0.1, 0.4, ..., 0.4]`` (``RegulatorConfig(theta0=None)``). It
#: fits this example's scale only (psi summing to 0.4 (p + 2) against gamma1 + gamma2 = 2.1), and phi_hat_0 =
#: 0.1 is inside (19)'s set only for phi_min < 0.1: with PHI_MIN it is lifted by L at k = 0 (``project_theta0``).
#: ``NominalTheta0`` builds the start from a nominal plant instead.
THETA0_PHI, THETA0_PSI = PAPER_THETA0_PHI, PAPER_THETA0_PSI
#: The paper does not state phi_min (Assumption 2). 0.5 admits every plant with ``a T >= -ln 2`` and
#: leaves a margin of 2x below the example's phi = 1.05.
PHI_MIN = 0.5
#: The paper does not state gamma_min (Assumption 3). 0.01 is far below the example's
#: gamma1 + gamma2 = 2.1; it only matters when L's reset (22) fires.
GAMMA_MIN = 0.01
#: The paper does not state k0; 0 adapts from the first step on.
K0 = 0
#: The twelve (p, d) cases of Figs. 2-7: p = 5 with d = 0..5, p = 10 with d = 5..10.
CASES = tuple((5, d) for d in range(6)) + tuple((10, d) for d in range(5, 11))


def plant(d) -> DiscretePlant:
    """Plant (45) with delay ``d`` (an int or an array of ints)."""
    return DiscretePlant(PHI, GAMMA1, GAMMA2, d)


def config(p) -> RegulatorConfig:
    """The Section 4 regulator for delay bound ``p``: ``P0 = 5 I``, ``theta0 = [0.1, 0.4, ..., 0.4]``."""
    return RegulatorConfig(p=p, phi_min=PHI_MIN, gamma_min=GAMMA_MIN, P0=P0, theta0=None, k0=K0)
