"""The edge map f of the distance g (thesis eq. 2.2): large on the target, zero far from it.

``f = exp(-g^2 / (2 sigma^2))``, peak 1 and dimensionless (Xu & Prince's normalisation, the
default), or the thesis's ``f = exp(-g^2 / (2 sigma^2)) / (sigma sqrt(2 pi))``, peak
``1 / (sigma sqrt(2 pi))`` in inverse length units.

**What the normalisation does to alpha.** The thesis's f is the normalised one divided by
``sigma sqrt(2 pi)``, so its ``|grad f|^2`` is the normalised one times ``1 / (2 pi sigma^2)``.
Put into the GVF (eq. 2.1) and multiplied by ``2 pi sigma^2``, that says: the thesis's ``alpha``
acts as a normalised ``alpha_hat = 2 pi sigma^2 alpha``, and its ``U`` is the normalised ``U``
divided by ``sigma sqrt(2 pi)``. With the normalised f, alpha is dimensionless and means the
same at every sigma and in every length unit; with the thesis's, the effect of a given alpha
moves with sigma (the thesis's ``alpha = 0.2`` at ``sigma = 0.5`` is a normalised 0.31) and
alpha carries units of 1/length^2.
"""

from __future__ import annotations

import numpy as np

from .errors import ParameterError


def edge_map(g: np.ndarray, sigma: float, normalise: bool = True) -> np.ndarray:
    """The edge map of a distance field.

    Parameters
    ----------
    g : (n,) float64, distance to the target (unsigned or signed), in length units.
    sigma : width of the edge, in the same length units (the pipeline converts its scale-free
        sigma, a fraction of the target's size, to this). ``f`` falls to one half at
        ``|g| = sigma sqrt(2 ln 2) = 1.18 sigma``: the thesis calls its sigma the full width at
        half maximum, but in eq. 2.2 it is the Gaussian's standard deviation (the full width
        at half maximum is 2.35 sigma).
    normalise : peak 1 (dimensionless) if True, else the thesis's ``1 / (sigma sqrt(2 pi))``.

    Returns
    -------
    (n,) float64, ``f``: dimensionless when normalised, in 1/length otherwise.
    """
    if not np.isfinite(sigma) or sigma <= 0:
        raise ParameterError(f"the edge-map width sigma must be positive, got {sigma}")
    g = np.asarray(g, dtype=np.float64)
    f = np.exp(-(g * g) / (2.0 * sigma * sigma))
    return f if normalise else f / (sigma * np.sqrt(2.0 * np.pi))
