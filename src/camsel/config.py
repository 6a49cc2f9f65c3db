"""Defaults of the world and the run (SPEC §2, §5, §9, §10), one place for every number."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from camsel.costs import COSTS  # noqa: F401 — the cost names live with their formula

FIRST_LEVELS = ("greedy", "max", "matching")  # matching: maximum-weight level 0
RAYS = (2, 3)
ASSIGNS = ("greedy", "global")  # im_overlap: the report's row-greedy reading, or optimal
REPORT_FIRST_LEVELS = ("greedy", "max")  # the report's own (its experiment grid)


@dataclass(frozen=True)
class WorldConfig:
    """Parameters of the simulated world (SPEC §2, §5). Metres, radians, pixels."""

    volume: float = 5.0            # cube side, m
    voxel: float = 0.20            # voxel edge d, m
    half_angle: float = np.pi / 6  # θ*, half the π/3 field of view
    near: float = 1.0              # m (the report's §1 uses 0.5)
    far: float = 5.0               # m
    width: int = 1024              # px
    height: int = 1024             # px
    sigma: float = 0.05            # prediction error σ, m
    marker_radius: float = 0.02    # m
    pixel_noise: float = 0.3       # px, std of centroid noise
    dropout: float = 0.0           # probability a visible blob is lost
    spurious: float = 0.0          # mean spurious blobs per camera per frame (Poisson)
    occluders: int = 0             # opaque spheres standing in for bodies
    occluder_radius: float = 0.25  # m

    def as_dict(self) -> dict:
        return asdict(self)


DEFAULT_RATE_HZ = 120.0
