"""Space partition and overlap graph (SPEC §4, §7 "overlap graph").

V_j is the set of voxels whose centroid is in view of camera j under the general view test of
SPEC §2 (:func:`camsel.geometry.in_view`). Voxels are the flat C-order indices of
:func:`camsel.geometry.voxel_centroids`. A partition is an (N, V) bool array, row j = V_j.

Bit-exactness: :func:`space_partition` evaluates exactly the same element-wise float operations as
:func:`voxel_set` (``world_to_cameras`` is bit-identical to ``world_to_camera`` and the batched view
test below repeats ``in_view``'s arithmetic), so a camera node computing its own V_j alone agrees
with the in-process partition bit for bit. The tests pin this equality.
"""

from __future__ import annotations

import numpy as np

from camsel.geometry import Rig, in_view, voxel_axes, voxel_centroids, world_to_camera

# Camera-chunk size bound: cameras × voxels per chunk. Small enough to stay in cache-friendly
# temporaries (~a few MB each), large enough that numpy call overhead is negligible.
_CHUNK_POINTS = 1 << 15


def voxel_set(rig: Rig, j: int) -> np.ndarray:
    """(V,) bool — voxels whose centroid is in view of camera ``j`` (SPEC §4, general test of §2)."""
    cent = voxel_centroids(rig.volume, rig.voxel, rig.origin)
    P = world_to_camera(cent, rig.R_wc[j], rig.T_wc[j])
    return in_view(P, rig.K[j], int(rig.width[j]), int(rig.height[j]),
                   float(rig.near[j]), float(rig.far[j]))


def _chunk_in_view(axes: list[np.ndarray], rig: Rig, s: slice) -> np.ndarray:
    """View test of cameras ``s`` on every voxel centroid → (n, V) bool.

    Same float operations, in the same order, as ``world_to_camera`` + ``project`` + ``in_view``,
    so bit-identical to :func:`voxel_set`. Only the evaluation is cheaper: the grid is a tensor
    product, so each camera coordinate ``(d0·R0k + d1·R1k) + d2·R2k`` is built from per-axis terms
    by broadcasting (d0 depends on a only, …) instead of per voxel.
    """
    R, T, K = rig.R_wc[s], rig.T_wc[s], rig.K[s]
    n = R.shape[0]
    pa, pb, pc = axes
    da = pa[None, :] - T[:, 0, None]   # (n, na)
    db = pb[None, :] - T[:, 1, None]
    dc = pc[None, :] - T[:, 2, None]
    shape = (n, pa.size * pb.size * pc.size)
    P = []
    for k in range(3):  # the three camera axes, not a loop over data
        ab = (da * R[:, 0, k, None])[:, :, None] + (db * R[:, 1, k, None])[:, None, :]
        P.append((ab[:, :, :, None] + (dc * R[:, 2, k, None])[:, None, None, :]).reshape(shape))
    x, y, z = P
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = x / z
        yn = y / z
    u = K[:, 0, 0, None] * xn
    u += K[:, 0, 1, None] * yn
    u += K[:, 0, 2, None]
    v = K[:, 1, 1, None] * yn
    v += K[:, 1, 2, None]
    dist = x * x
    dist += y * y
    dist += z * z
    np.sqrt(dist, out=dist)
    w = rig.width[s].astype(np.float64)[:, None]
    h = rig.height[s].astype(np.float64)[:, None]
    with np.errstate(invalid="ignore"):
        ok = z > 0
        ok &= u >= 0
        ok &= u < w
        ok &= v >= 0
        ok &= v < h
        ok &= dist >= rig.near[s, None]
        ok &= dist <= rig.far[s, None]
    return ok


def space_partition(rig: Rig) -> np.ndarray:
    """(N, V) bool — row j is V_j (SPEC §4); bit-identical to :func:`voxel_set` per camera.

    Vectorised over voxels and over chunks of cameras (about ``_CHUNK_POINTS`` camera-voxel
    pairs per chunk), so memory stays bounded and far larger volumes work: when one camera's
    voxels alone exceed the bound, the grid is also cut into slabs along its first axis.
    """
    axes = voxel_axes(rig.volume, rig.voxel, rig.origin)
    na, nb, nc = (a.size for a in axes)
    n, V = rig.n_cameras, na * nb * nc
    out = np.empty((n, V), dtype=bool)
    if V == 0:
        return out
    step = max(1, _CHUNK_POINTS // V)
    slab = max(1, _CHUNK_POINTS // (nb * nc)) if V > _CHUNK_POINTS else na
    for a0 in range(0, n, step):
        s = slice(a0, min(n, a0 + step))
        for b0 in range(0, na, slab):  # one slab unless the volume is huge
            b1 = min(na, b0 + slab)
            out[s, b0 * nb * nc:b1 * nb * nc] = _chunk_in_view([axes[0][b0:b1], axes[1], axes[2]],
                                                              rig, s)
    return out


def cameras_per_voxel(partition: np.ndarray) -> np.ndarray:
    """(V, N) bool — the inverse map of SPEC §4: row v lists the cameras seeing voxel v.

    It is simply the transpose of the partition (a contiguous copy, so rows are cheap to read).
    """
    return np.ascontiguousarray(np.asarray(partition, dtype=bool).T)


def overlap_counts(partition: np.ndarray) -> np.ndarray:
    """(N, N) int64 — |V_j ∩ V_k|; the diagonal is |V_j|.

    A float matmul of 0/1 matrices is exact while every partial sum is an integer below the
    mantissa limit (2**24 for float32, 2**53 for float64), whatever BLAS's summation order.
    """
    A = np.asarray(partition, dtype=bool)
    V = A.shape[1]
    dtype = np.float32 if V < (1 << 24) else np.float64
    M = A.astype(dtype)
    return np.rint(M @ M.T).astype(np.int64)


def overlap_graph(counts: np.ndarray, cap: int | None = None) -> np.ndarray:
    """(N, N) bool adjacency: edge j–k iff |V_j ∩ V_k| > 0 (j ≠ k); symmetric, False diagonal.

    With ``cap`` K, each camera keeps only its K strongest positive overlaps (ties: lower camera
    id first) and the graph is the union of the kept edges, so it stays symmetric and a camera may
    end up with more than K neighbours (edges kept by the other side).
    """
    C = np.asarray(counts)
    n = C.shape[0]
    pos = C > 0
    np.fill_diagonal(pos, False)
    if cap is None:
        return pos
    if cap < 0:
        raise ValueError(f"cap must be >= 0, got {cap}")
    # Score −1 for non-candidates; a stable sort on −score keeps lower ids first among ties.
    score = np.where(pos, C, -1).astype(np.int64)
    order = np.argsort(-score, axis=1, kind="stable")[:, :cap]
    keep = np.zeros((n, n), dtype=bool)
    rows = np.repeat(np.arange(n), order.shape[1])
    keep[rows, order.ravel()] = True
    keep &= pos
    return keep | keep.T


def neighbours(adjacency: np.ndarray, j: int) -> np.ndarray:
    """(k,) int64 ascending ids of camera ``j``'s neighbours in ``adjacency``."""
    return np.flatnonzero(np.asarray(adjacency)[j]).astype(np.int64)
