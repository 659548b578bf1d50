"""scipy's least-squares losses as IRLS weights and costs, for the Gauss-Newton paths.

z = (r / scale)^2; trf minimises sum scale^2 rho(z) / 2. The weight rho'(z) turns a
Gauss-Newton step into the iteratively reweighted step of the same minimiser.
"""

from __future__ import annotations

import numpy as np


def irls_weights(r: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """IRLS weights rho'(z), z = (r / scale)^2, of scipy's loss functions."""
    if loss == "linear":
        return np.ones_like(r)
    z = (r / scale) ** 2
    if loss == "soft_l1":
        return 1.0 / np.sqrt(1.0 + z)
    if loss == "huber":
        return np.where(z <= 1.0, 1.0, 1.0 / np.sqrt(np.maximum(z, 1.0)))
    if loss == "cauchy":
        return 1.0 / (1.0 + z)
    return 1.0 / (1.0 + z**2)


def robust_cost(r: np.ndarray, loss: str, scale: float) -> np.ndarray:
    """Sum over edges of scale^2 rho(z), per frame (the quantity trf minimises, times 2)."""
    z = (r / scale) ** 2
    if loss == "linear":
        rho = z
    elif loss == "soft_l1":
        rho = 2.0 * (np.sqrt(1.0 + z) - 1.0)
    elif loss == "huber":
        rho = np.where(z <= 1.0, z, 2.0 * np.sqrt(np.maximum(z, 1.0)) - 1.0)
    elif loss == "cauchy":
        rho = np.log1p(z)
    else:
        rho = np.arctan(z)
    return (scale**2 * rho).sum(axis=-1)
