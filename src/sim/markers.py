"""Markers: predictions, truth and their random walk over frames (SPEC §5). Metres.

Frame 0: predictions x̂_m uniform in the capture volume (the rig's box [o, o + V); without a rig
the cube [0, L)³ of the world config), truth x_m = x̂_m + w, w ~ N(0, σ² I), reflected into the
volume like every later step.
Frame t+1: x(t+1) = x(t) + w(t) and the prediction is x̂(t+1|t) = x(t). Given the volume, the
walk reflects at its faces (SPEC §5 is silent on bounds; unbounded, markers drift ~1.6 m per
1,000 frames and a long run would empty the capture volume, which no motion-capture session does).
"""

from __future__ import annotations

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError

DEFAULT_WORLD = WorldConfig()  # frozen: safe as a shared default


def initial_markers(m: int, rng: np.random.Generator, config: WorldConfig = DEFAULT_WORLD,
                    box: tuple[np.ndarray, np.ndarray] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Frame-0 markers: ``(pred (M, 3), truth (M, 3))`` in metres (SPEC §5).

    box : ``(lo, size)`` (3,) each — the capture volume [lo, lo + size) (a rig's ``origin`` and
    ``volume``); default the cube [0, L) with L = ``config.volume``.
    Draw order: predictions ``rng.uniform(lo, lo + size, (M, 3))``, then noise
    ``rng.normal(0, σ, (M, 3))`` with σ = ``config.sigma``. Marker id = row index. For the cube
    at 0 the draws are bit for bit those of the scalar bounds.
    """
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 0:
        raise InputError(f"number of markers must be an integer >= 0, got {m!r}")
    lo, size = (np.zeros(3), np.full(3, float(config.volume))) if box is None else \
        (np.asarray(box[0], float), np.asarray(box[1], float))
    pred = rng.uniform(lo, lo + size, (int(m), 3))
    truth = reflect(pred + rng.normal(0.0, float(config.sigma), (int(m), 3)), lo, size)
    return pred, truth


def reflect(x: np.ndarray, origin: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Points ``x`` (M, 3) reflected into the box [o, o + L] on each axis, from any distance (a
    point inside is returned unchanged, bit for bit)."""
    o, L = np.asarray(origin, float), np.asarray(size, float)
    y = np.abs(x - o)                                       # reflect at o
    y = L - np.abs(L - np.mod(y, 2 * L))                    # reflect at o + L
    # Only points outside move: inside ones keep their bits (o + (x − o) need not be x).
    return np.where((x >= o) & (x <= o + L), x, o + y)


def step(truth: np.ndarray, rng: np.random.Generator, sigma: float,
         volume: float | np.ndarray | None = None, origin: np.ndarray | None = None
         ) -> tuple[np.ndarray, np.ndarray]:
    """One random-walk step (SPEC §5): ``(pred = copy of x(t), x(t+1) = x(t) + w)``, w ~ N(0, σ² I).

    truth : (M, 3) metres. One draw ``rng.normal(0, σ, (M, 3))``. The input is not modified.
    volume : the volume's sides L (a cube side, or (3,)); when given, x(t+1) is reflected into
    [o, o + L] on each axis, o = ``origin`` (default 0).
    """
    truth = np.asarray(truth, dtype=float)
    pred = truth.copy()
    nxt = truth + rng.normal(0.0, float(sigma), truth.shape)
    if volume is not None:
        nxt = reflect(nxt, np.zeros(3) if origin is None else origin, np.broadcast_to(volume, 3))
    return pred, nxt
