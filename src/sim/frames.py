"""The frame source of the simulated world (SPEC §5): predictions, images and truth per frame.

Seed derivation (one user seed → independent streams, reproducible in any process):
``root = np.random.SeedSequence(seed)`` and child i is ``SeedSequence(seed, spawn_key=(i,))``
(≡ ``root.spawn(4)[i]``), each fed to ``np.random.default_rng``:

* child 0 — the rig (:func:`rig_rng`, used by ``camsel rig`` and the simulations),
* child 1 — markers (initial positions and the random walk),
* child 2 — rendering (pixel noise, dropout, spurious blobs, shuffling): frame t draws from its
  own grandchild ``SeedSequence(seed, spawn_key=(2, t))`` (≡ ``root.spawn(4)[2].spawn(t + 1)[t]``,
  :func:`render_rng`), so frame t's images depend on (seed, t) alone, never on which earlier
  frames were rendered,
* child 3 — the occluders.

So changing e.g. ``dropout`` or the occluder count never changes marker positions or the rig, and
a real-time sim that skips a frame's render (:meth:`FrameSource.advance` without
:meth:`FrameSource.render`) still plays the same world, bit for bit, in every frame it sends.
The markers' random walk is one sequential stream: the world moves on every frame, rendered or not.
(Beware: ``SeedSequence([seed, 0])`` is *not* a distinct stream — it equals ``SeedSequence(seed)``
because the entropy pool pads with zeros; hence ``spawn_key``.)
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np

from camsel.config import WorldConfig
from camsel.errors import InputError
from camsel.geometry import Rig
from sim.markers import initial_markers, step
from sim.render import Images, random_occluders, render_images

RIG_STREAM, MARKER_STREAM, RENDER_STREAM, OCCLUDER_STREAM = 0, 1, 2, 3
DEFAULT_WORLD = WorldConfig()  # frozen: safe as a shared default


def _check_seed(seed: int) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise InputError(f"seed must be an integer >= 0, got {seed!r}")
    return int(seed)


def stream_rng(seed: int, stream: int) -> np.random.Generator:
    """Generator of child ``stream`` of the user's ``seed`` (see the module docstring)."""
    return np.random.default_rng(np.random.SeedSequence(_check_seed(seed), spawn_key=(int(stream),)))


def render_rng(seed: int, t: int) -> np.random.Generator:
    """Generator of frame ``t``'s render: ``SeedSequence(seed, spawn_key=(RENDER_STREAM, t))``."""
    if isinstance(t, bool) or not isinstance(t, int | np.integer) or t < 0:
        raise InputError(f"frame must be an integer >= 0, got {t!r}")
    return np.random.default_rng(
        np.random.SeedSequence(_check_seed(seed), spawn_key=(RENDER_STREAM, int(t))))


def rig_rng(seed: int) -> np.random.Generator:
    """The generator that ``generate_rig`` gets for ``seed``: child 0 of ``SeedSequence(seed)``."""
    return stream_rng(seed, RIG_STREAM)


@dataclass(frozen=True, eq=False)
class Frame:
    """One frame of the world (SPEC §5).

    frame : frame index t (0, 1, ...); predictions : (M, 3) x̂(t|t−1) in metres (what cameras get);
    images : every camera's blobs; truth : (M, 3) true positions x(t) (simulator only).
    """

    frame: int
    predictions: np.ndarray
    images: Images
    truth: np.ndarray


class FrameSource:
    """Iterator of :class:`Frame` 0, 1, 2, ... (endless; stop with ``itertools.islice``).

    Frame 0 uses :func:`~sim.markers.initial_markers`, later frames :func:`~sim.markers.step` with σ
    = ``config.sigma``, both in the rig's volume (its ``origin`` and ``volume``). ``occluders``
    spheres (default ``config.occluders``) of radius ``config.occluder_radius`` are drawn once and
    stay put. Same arguments → same frames, bit for bit.

    ``next(source)`` is :meth:`advance` then :meth:`render`. A player that sends only some frames
    calls :meth:`advance` for every frame (the world moves on) and :meth:`render` only for the frames
    it sends: their images equal the full iteration's, since frame t's render draws only from
    :func:`render_rng` (seed, t).

    ``motion`` (a :class:`sim.motion.Motion`) replaces the random walk: frame t's truth and
    predictions are the take's (absent markers: NaN truth rows, rendered nowhere).
    """

    def __init__(self, rig: Rig, n_markers: int, seed: int, config: WorldConfig = DEFAULT_WORLD,
                 occluders: int | None = None, motion: Any = None) -> None:
        self.motion = motion
        self.rig = rig
        self.n_markers = int(n_markers)
        self.config = config
        n_occ = config.occluders if occluders is None else occluders
        if isinstance(n_occ, bool) or not isinstance(n_occ, int | np.integer) or n_occ < 0:
            raise InputError(f"occluders must be an integer >= 0, got {n_occ!r}")
        self.seed = _check_seed(seed)
        self._markers = stream_rng(seed, MARKER_STREAM)
        self.occluders: np.ndarray | None = (
            random_occluders(int(n_occ), stream_rng(seed, OCCLUDER_STREAM), config,
                             (rig.origin, rig.volume))
            if n_occ > 0 else None)
        self._t = 0
        self._truth: np.ndarray | None = None

    def __iter__(self) -> Iterator[Frame]:
        return self

    def advance(self) -> tuple[int, np.ndarray, np.ndarray]:
        """Move the world to its next frame without rendering it: ``(t, predictions (M, 3),
        truth (M, 3))``, metres (SPEC §5: x̂(t|t−1) and x(t))."""
        t = self._t
        if self.motion is not None:
            pred, truth = self.motion.frame(t)
        elif self._truth is None:
            pred, truth = initial_markers(self.n_markers, self._markers, self.config,
                                          (self.rig.origin, self.rig.volume))
        else:
            pred, truth = step(self._truth, self._markers, self.config.sigma, self.rig.volume,
                               self.rig.origin)
        self._truth = truth
        self._t += 1
        return t, pred, truth

    def render(self, t: int, truth: np.ndarray) -> Images:
        """Every camera's blobs of frame ``t`` whose true positions are ``truth`` (M, 3), from
        frame t's own generator (:func:`render_rng`): the same images whichever frames were
        rendered before."""
        rng = render_rng(self.seed, t)
        if self.motion is not None:
            from sim.motion import render_present
            return render_present(self.rig, truth, rng, self.config, self.occluders)
        return render_images(self.rig, truth, rng, self.config, self.occluders)

    def __next__(self) -> Frame:
        t, pred, truth = self.advance()
        return Frame(frame=t, predictions=pred, images=self.render(t, truth), truth=truth)
