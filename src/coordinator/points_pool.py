"""Where the coordinator matches each frame's rays (``points_workers`` of the run spec; SPEC §9b).

``0``: one thread of the coordinator's own process, one frame at a time. Its
matching shares the interpreter with the coordinator's handlers and runs on one core at most, so
one core caps the rate at which every frame gets its points (at N = 20, M = 300, ~40 ms a
frame: ~24 Hz). ``P ≥ 1``: P processes of the coordinator's own, started (``spawn``: the
coordinator has Zenoh's threads, which a fork would not carry; each re-imports the coordinator's
main module, which every camsel entry point guards) and warmed up before any frame, up to P
frames at a time; their CPU is counted as the coordinator's. The run spec's default, ``auto``,
is one process per core of the coordinator's host in real time and the thread in lock-step
(:func:`camsel.runspec.points_workers_for`). Either way the points of a frame
are :func:`points_fields`' on the same inputs, bit for bit, and they are handed on in the order
the frames were taken.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import queue
import threading
from collections import deque
from collections.abc import Callable
from concurrent.futures import Executor, Future, ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path
from typing import Any

import numpy as np

from camsel.process import parent_death_signal
from coordinator.points import PointsConfig, frame_points
from coordinator.tree import association_tree

Blobs = dict[int, tuple[np.ndarray, np.ndarray | None]]
_TICKS = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100  # /proc's CPU unit, per s


def points_fields(cfg: PointsConfig, tree: dict[str, Any], blobs: Blobs) -> dict[str, Any]:
    """One frame's ``points`` message fields (docs/protocol.md §4) from its blobs and tree."""
    rec, residual_mm, ns = frame_points(cfg, blobs, tree)
    return {"points": rec.points, "n_rays": rec.n_rays, "residual_mm": residual_mm,
            "ray_tests": sum(lv.ray_tests for lv in rec.levels), "reconstruct_ms": ns / 1e6,
            "missing": [j for j in range(cfg.rig.n_cameras) if j not in blobs]}


def warm_up(cfg: PointsConfig) -> None:
    """The matching's first numpy calls, outside any frame's budget."""
    n = cfg.rig.n_cameras
    frame_points(cfg, {}, association_tree(np.zeros((n, n))))


# A matching process's settings: set once, as it starts (the pool's initializer), in that
# process only; the coordinator's own process never sets it.
_WORKER_CFG: PointsConfig | None = None


def _worker_start(cfg: PointsConfig) -> None:
    global _WORKER_CFG
    parent_death_signal()  # the coordinator killed: this process goes with it
    _WORKER_CFG = cfg
    warm_up(cfg)


def _worker_fields(tree: dict[str, Any], blobs: Blobs) -> dict[str, Any]:
    assert _WORKER_CFG is not None
    return points_fields(_WORKER_CFG, tree, blobs)


class PointsPool:
    """Matches the frames of a queue of ``(t, tree, blobs)`` jobs and hands each frame's fields
    (None: its matching failed, logged) to ``publish(t, fields)``, in the order taken."""

    def __init__(self, cfg: PointsConfig, publish: Callable[[int, dict[str, Any] | None], None],
                 log: logging.Logger) -> None:
        self.cfg, self.publish, self.log = cfg, publish, log
        self.slots = threading.Semaphore(max(1, cfg.workers))
        self.lock = threading.Lock()
        self.order: deque[int] = deque()  # frames taken, not yet handed on
        self.done: dict[int, dict[str, Any] | None] = {}
        self.thread = ThreadPoolExecutor(1, thread_name_prefix="points")
        self.pool: Executor | None = None
        warm_up(cfg)
        if cfg.workers:
            self.pool = ProcessPoolExecutor(cfg.workers, multiprocessing.get_context("spawn"),
                                            initializer=_worker_start, initargs=(cfg,))
            try:  # one job each, submitted together: every process started and warmed up
                for f in [self.pool.submit(int, 0) for _ in range(cfg.workers)]:
                    f.result()
            except Exception as exc:  # noqa: BLE001 — the take goes on, matched in-process
                self.log.error("the %d matching processes did not start (%s): the coordinator "
                               "matches in its own process, one frame at a time",
                               cfg.workers, exc)
                self.pool.shutdown(wait=True, cancel_futures=True)
                self.pool = None
            else:
                self.log.info("matching in %d processes of its own", cfg.workers)

    def _submit(self, tree: dict[str, Any], blobs: Blobs) -> Future:
        if self.pool is not None:
            try:
                return self.pool.submit(_worker_fields, tree, blobs)
            except BrokenProcessPool:  # a matching process died: the rest of the take in-process
                self.log.error("a matching process died: the coordinator matches in its own "
                               "process from here on, one frame at a time")
                self.pool = None
        return self.thread.submit(points_fields, self.cfg, tree, blobs)

    def run(self, jobs: queue.Queue) -> None:
        """The points thread: take a job whenever a matcher is free (so that in real time the
        queue keeps the newest frame meanwhile), forever."""
        while True:
            self.slots.acquire()
            t, tree, blobs = jobs.get()
            with self.lock:
                self.order.append(t)
            self._submit(tree, blobs).add_done_callback(lambda f, t=t: self._finished(t, f))

    def _finished(self, t: int, fut: Future) -> None:
        try:
            fields = fut.result()
        except BrokenProcessPool:
            fields = None
            self.log.error("frame %d: no points (a matching process died)", t)
        except Exception:  # noqa: BLE001 — a frame's failure must not end the matching
            fields = None
            self.log.exception("frame %d: no points", t)
        with self.lock:  # handed on under the lock: in order, whichever thread finishes
            self.done[t] = fields
            while self.order and self.order[0] in self.done:
                first = self.order.popleft()
                self.publish(first, self.done.pop(first))
        self.slots.release()

    def cpu_s(self) -> float:
        """User + system CPU seconds of the matching processes so far (0 with none): the
        kernel's count in /proc/<pid>/stat, as the role's CPU includes them."""
        procs = getattr(self.pool, "_processes", None) or {}
        total = 0.0
        for pid in list(procs):
            try:
                fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            except OSError:  # gone (or not Linux): its CPU is not counted
                continue
            total += (int(fields[11]) + int(fields[12])) / _TICKS
        return total

    def close(self) -> None:
        """Stop the matching processes, once the frame each is matching is done (the frames
        queued are given up), and reap them."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        self.thread.shutdown(wait=False, cancel_futures=True)
