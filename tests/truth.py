"""The tests' own reading of the paper, independent of the package: the true parameter vector of (6)-(7)."""

import numpy as np


def true_theta(phi, gamma1, gamma2, d, p):
    """(6)-(7) for delay bound p: ``[phi, psi_0 .. psi_{p+1}]`` with psi_d = gamma1, psi_{d+1} = gamma2;
    ``None`` when the plant is not of that form (a nonzero psi past p + 1)."""
    psi = np.zeros(p + 2)
    for index, gain in ((d, gamma1), (d + 1, gamma2)):
        if index <= p + 1:
            psi[index] = gain
        elif gain != 0.0:
            return None
    return np.r_[phi, psi]
