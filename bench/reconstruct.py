"""Real reconstruction, tree vs all pairs: `python bench/reconstruct.py [--frames F] [--cameras N]
[--markers M] [--match geometry|identity]`.

The frames are the offline world's (sim.simulate, defaults N = 20, M = 300, 0.3 px noise); each
frame's tree is the run's (quantity, greedy). Per frame it times, in this one process, the tree
path (back-projection + coordinator.reconstruct.reconstruct_tree) and the all-pairs baseline
(back-projection + sim.reconstruct.all_pairs), each as the median of repeated calls, wall and CPU
(process time: what a loaded machine does not inflate as much), and counts their ray tests. It
prints one table row per path and the ratios, with the core count and CPU model. Nothing is
asserted; real-time numbers measured while other work runs on the machine are noise.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np

from app.commands.capacity import cpu_model
from camsel.rays import back_project
from coordinator.reconstruct import MODES, reconstruct_tree
from sim.reconstruct import all_pairs, frame_labels, score_points
from sim.simulate import RunParams, combo_frames, make_rig, make_world


def _time(fn, runs: int) -> tuple[float, float]:
    """Median wall and CPU ms of ``runs`` calls (after one warm-up)."""
    fn()
    wall, cpu = [], []
    for _ in range(runs):
        w0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append((time.perf_counter() - w0) * 1e3)
        cpu.append((time.process_time() - c0) * 1e3)
    return statistics.median(wall), statistics.median(cpu)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--cameras", type=int, default=20)
    ap.add_argument("--markers", type=int, default=300)
    ap.add_argument("--runs", type=int, default=7, help="timed calls per frame and path")
    ap.add_argument("--match", choices=MODES, default="geometry")
    args = ap.parse_args()
    p = RunParams(cameras=args.cameras, markers=args.markers, frames=args.frames)
    rig = make_rig(p)
    world = make_world(rig, None)
    key = (p.cost, p.first_level)
    scratch: dict = {}
    rows: dict[str, list[tuple[float, float, int, int]]] = {"tree": [], "all pairs": []}
    for frame, out in combo_frames(p, world, [key], None, scratch):
        tree, im = out[key][1], frame.images
        labels = frame_labels(scratch["overlaps"], im.offsets) if args.match == "identity" else None
        recon_able = im.observed.sum(axis=0) >= p.rays

        def tree_path(im=im, tree=tree, labels=labels):
            return reconstruct_tree(back_project(rig, im.centroids, im.offsets, p.pixel_noise),
                                    tree, p.rays, args.match, labels)

        def all_pairs_path(im=im, labels=labels):
            return all_pairs(back_project(rig, im.centroids, im.offsets, p.pixel_noise), p.rays,
                             args.match, labels)

        rec = tree_path()
        ap_pts, _, rr, rp = all_pairs_path()
        tp_t = score_points(rec.points, frame.truth, recon_able)["true_positives"]
        tp_a = score_points(ap_pts, frame.truth, recon_able)["true_positives"]
        rows["tree"].append((*_time(tree_path, args.runs), sum(lv.ray_tests for lv in rec.levels),
                             tp_t))
        rows["all pairs"].append((*_time(all_pairs_path, args.runs), rr + rp, tp_a))
    load = os.getloadavg()[0]
    print(f"# camsel reconstruction — {os.cpu_count()} cores, {cpu_model()}, numpy "
          f"{np.__version__}; N={p.cameras} M={p.markers} rays={p.rays} {args.match} matching, "
          f"{args.frames} frames × {args.runs} runs; load average {load:.1f} at the end")
    print(f"{'path':10s} {'wall ms':>8s} {'CPU ms':>7s} {'ray tests':>10s} {'true pos.':>10s}")
    med = {}
    for name, r in rows.items():
        a = np.array(r, dtype=float)
        med[name] = a.mean(axis=0)
        w, c, t, tp = med[name]
        print(f"{name:10s} {w:8.2f} {c:7.2f} {t:10.0f} {tp:10.1f}")
    t, ap_ = med["tree"], med["all pairs"]
    print(f"tree / all pairs: wall {t[0] / ap_[0]:.3f}, CPU {t[1] / ap_[1]:.3f}, ray tests "
          f"{t[2] / ap_[2]:.3f}, true positives {t[3] / ap_[3]:.3f}")


if __name__ == "__main__":
    main()
