"""Benchmarks of the simulated world (SPEC §3, §5); run all with `python bench/core.py`."""

from __future__ import annotations

import numpy as np

from sim.frames import rig_rng, stream_rng
from sim.markers import initial_markers
from sim.render import render_images
from sim.rig import generate_rig

_RIG100 = generate_rig(100, rig_rng(0))
_, _TRUTH500 = initial_markers(500, stream_rng(0, 1))


def _render() -> None:
    render_images(_RIG100, _TRUTH500, np.random.default_rng(2))


def _rig200() -> None:
    generate_rig(200, rig_rng(1))


CASES = [
    ("render N=100 M=500", _render, 40.0),
    ("rig generate N=200", _rig200, 100.0),
]
