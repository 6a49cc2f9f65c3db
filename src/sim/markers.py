"""Markers: predictions, truth and their random walk over frames (SPEC §5). Metres.

Frame 0: predictions x̂_m uniform in the cube [0, L)³, truth x_m = x̂_m + w, w ~ N(0, σ² I).
Frame t+1: x(t+1) = x(t) + w(t) and the prediction is x̂(t+1|t) = x(t). Given the volume side, the
walk reflects at the volume's faces (SPEC §5 is silent on bounds; unbounded, markers drift ~1.6 m per
1,000 frames and a long run would empty the capture volume, which no motion-capture session does).
"""

from __future__ import annotations

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError

DEFAULT_WORLD = WorldConfig()  # frozen: safe as a shared default


def initial_markers(m: int, rng: np.random.Generator,
                    config: WorldConfig = DEFAULT_WORLD) -> tuple[np.ndarray, np.ndarray]:
    """Frame-0 markers: ``(pred (M, 3), truth (M, 3))`` in metres (SPEC §5).

    Draw order: predictions ``rng.uniform(0, L, (M, 3))``, then noise ``rng.normal(0, σ, (M, 3))``
    with L = ``config.volume`` and σ = ``config.sigma``. Marker id = row index.
    """
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 0:
        raise InputError(f"number of markers must be an integer >= 0, got {m!r}")
    pred = rng.uniform(0.0, float(config.volume), (int(m), 3))
    truth = pred + rng.normal(0.0, float(config.sigma), (int(m), 3))
    return pred, truth


def step(truth: np.ndarray, rng: np.random.Generator, sigma: float,
         volume: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """One random-walk step (SPEC §5): ``(pred = copy of x(t), x(t+1) = x(t) + w)``, w ~ N(0, σ² I).

    truth : (M, 3) metres. One draw ``rng.normal(0, σ, (M, 3))``. The input is not modified.
    volume : cube side L; when given, x(t+1) is reflected into [0, L] on each axis.
    """
    truth = np.asarray(truth, dtype=float)
    pred = truth.copy()
    nxt = truth + rng.normal(0.0, float(sigma), truth.shape)
    if volume is not None:
        L = float(volume)
        nxt = np.abs(nxt)                                   # reflect at 0
        nxt = L - np.abs(L - np.mod(nxt, 2 * L))            # reflect at L (any distance)
    return pred, nxt
