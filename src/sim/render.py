"""Camera images of the true markers: blobs, occlusion, dropout, spurious blobs (SPEC §5).

Pipeline for every (camera j, marker m), vectorised over all cameras × markers:

1. ``P_c = R_wcᵀ (x_m − T_wc)``; candidate iff ``camsel.geometry.in_view`` (z_c > 0, projection in
   [0, W) × [0, H), near ≤ ‖P_c‖ ≤ far) with camera j's own K, W, H, near, far.
2. (b) Opaque spheres ``[x, y, z, r]``: a candidate is dropped if the segment camera centre → marker
   passes strictly within r of a sphere centre (a marker inside a sphere is hidden too).
3. (a) Marker–marker merging: the image disc of a marker has radius ρ = f·r_marker/z_c px
   (f = K[0, 0]). Discs with centre distance < ρ_a + ρ_b overlap; the connected components of
   the overlap graph (clusters of any size) each make one blob whose centroid is the mean of the
   members' projections and whose ground truth is the member nearest the camera (smallest ‖P_c‖,
   ties: lowest marker id); the other members are occluded. Candidate pairs come from a sweep
   over u (sorting), not from all pairs.
4. Pixel noise N(0, σ_px²) on each blob centroid, clipped to the image [0, W) × [0, H).
5. (c) Dropout: each blob is lost with probability ``config.dropout``.
6. (c) Spurious blobs: Poisson(``config.spurious``) per camera, uniform in the image, truth −1.
7. Each camera's blobs are shuffled (a camera never learns truth from the order).

Random draws, always all of them and in this order, from the one ``rng``: noise (B₀, 2) for the B₀
merged blobs, dropout uniforms (B₀,), spurious counts (N,), spurious positions (S, 2), shuffle keys
(B,). So the same rng state gives bit-identical :class:`Images`, and changing ``dropout`` does not
change the noise of the surviving blobs.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from camsel.config import WorldConfig
from camsel.geometry import Rig

DEFAULT_WORLD = WorldConfig()  # frozen: safe as a shared default


@dataclass(frozen=True, eq=False)
class Images:
    """Every camera's blobs of one frame (SPEC §5).

    Attributes
    ----------
    centroids : (B, 2) float64 — blob centroids (u, v) in pixels, all cameras concatenated.
    offsets : (N+1,) int64 — camera j's blobs are rows ``offsets[j]:offsets[j+1]``, already
        shuffled.
    truth : (B,) int64 — ground-truth marker id of each blob, −1 for spurious (simulator only).
    observed : (N, M) bool — ``observed[j, m]`` iff camera j has a blob whose truth is m
        (O_j of SPEC §9).
    """

    centroids: np.ndarray
    offsets: np.ndarray
    truth: np.ndarray
    observed: np.ndarray

    @property
    def n_cameras(self) -> int:
        return int(self.offsets.size - 1)

    def blobs(self, j: int) -> np.ndarray:
        """(B_j, 2) centroids camera j receives, in its (shuffled) order."""
        return self.centroids[self.offsets[j]:self.offsets[j + 1]]

    def truth_of(self, j: int) -> np.ndarray:
        """(B_j,) ground-truth marker ids of camera j's blobs (−1 = spurious), same order."""
        return self.truth[self.offsets[j]:self.offsets[j + 1]]

    def same_as(self, other: Images) -> bool:
        """Bit-exact equality of every field."""
        return all(np.array_equal(getattr(self, f), getattr(other, f))
                   for f in ("centroids", "offsets", "truth", "observed"))


def random_occluders(k: int, rng: np.random.Generator, config: WorldConfig = DEFAULT_WORLD,
                     box: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(K, 4) opaque spheres ``[x, y, z, r]``, r = ``config.occluder_radius``, centres uniform
    in the volume shrunk by r on each side (an axis shorter than 2r: its whole extent). One draw
    (K, 3). box : ``(lo, size)`` of the volume (a rig's origin and volume); default the cube
    [0, ``config.volume``).
    """
    r = float(config.occluder_radius)
    o, L = (np.zeros(3), np.full(3, float(config.volume))) if box is None else \
        (np.asarray(box[0], float), np.asarray(box[1], float))
    room = L > 2 * r
    lo, hi = np.where(room, o + r, o), np.where(room, o + L - r, o + L)
    centres = rng.uniform(lo, hi, (int(k), 3))
    return np.concatenate([centres, np.full((int(k), 1), r)], axis=1)


def _occluded(cam_centre: np.ndarray, points: np.ndarray, spheres: np.ndarray) -> np.ndarray:
    """(P,) True where segment cam_centre[p] → points[p] (both (P, 3)) passes within r of a sphere.

    spheres : (K, 4) ``[x, y, z, r]``. Closest point of the segment to each centre, vectorised
    over (P, K).
    """
    d = points - cam_centre                                          # (P, 3)
    dd = d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2                  # (P,)
    hit = np.zeros(points.shape[0], dtype=bool)
    # Chunk the spheres so the (P, K) temporaries stay small for many occluders.
    for s in range(0, spheres.shape[0], 16):
        sp = spheres[s:s + 16]
        c = sp[None, :, :3] - cam_centre[:, None, :]                 # (P, k, 3)
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (c[..., 0] * d[:, None, 0] + c[..., 1] * d[:, None, 1]
                 + c[..., 2] * d[:, None, 2]) / dd[:, None]
        t = np.clip(np.nan_to_num(t), 0.0, 1.0)
        q = t[..., None] * d[:, None, :] - c                         # closest point − centre
        q2 = q[..., 0] ** 2 + q[..., 1] ** 2 + q[..., 2] ** 2
        hit |= np.any(q2 < sp[None, :, 3] ** 2, axis=1)
    return hit


def _components(n: int, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(n,) label = smallest node index of its connected component for undirected edges a–b."""
    lab = np.arange(n)
    if a.size == 0:
        return lab
    while True:
        m = np.minimum(lab[a], lab[b])
        new = lab.copy()
        np.minimum.at(new, a, m)
        np.minimum.at(new, b, m)
        new = new[new]  # pointer jumping: follow labels towards the root
        if np.array_equal(new, lab):
            return lab
        lab = new


def _merge(cam: np.ndarray, u: np.ndarray, v: np.ndarray, rho: np.ndarray,
           stride: float) -> np.ndarray:
    """Component label (smallest member index) of every visible entry; entries are camera-major.

    Discs (u, v, ρ) overlap iff centre distance < ρ_a + ρ_b; only discs with |u_a − u_b| ≤ 2ρ_max
    can, so candidates come from a sweep over the sort key ``camera·stride + u`` (stride exceeds
    W + 2ρ_max, so windows never cross cameras).
    """
    n = u.size
    if n < 2:
        return np.arange(n)
    window = 2.0 * float(rho.max())
    key = cam * stride + u
    order = np.argsort(key, kind="stable")
    ks = key[order]
    hi = np.searchsorted(ks, ks + window, side="right")
    counts = hi - np.arange(n) - 1
    total = int(counts.sum())
    if total == 0:
        return np.arange(n)
    ia = np.repeat(np.arange(n), counts)
    start = np.cumsum(counts) - counts
    ib = ia + 1 + (np.arange(total) - np.repeat(start, counts))
    a, b = order[ia], order[ib]
    du, dv, rr = u[a] - u[b], v[a] - v[b], rho[a] + rho[b]
    edge = du * du + dv * dv < rr * rr
    return _components(n, a[edge], b[edge])


def _project_all(rig: Rig, truth: np.ndarray) -> tuple[np.ndarray, ...]:
    """Every camera's view of every marker, one broadcast: (x, y, z, u, v, dist), each (N, M).

    The element-wise operations of :func:`camsel.geometry.world_to_cameras`, ``project`` and
    ``in_view`` in their order (x = (d0·R00 + d1·R10) + d2·R20 with d = x_m − T_wc;
    u = (K00·x/z + K01·y/z) + K02; v = K11·y/z + K12; dist = √((x² + y²) + z²)), so the values
    are theirs bit for bit, without a call per camera.
    """
    R, T, K = rig.R_wc, rig.T_wc, rig.K
    d = [truth[:, c] - T[:, c, None] for c in range(3)]  # the three coordinates, not data
    x, y, z = (d[0] * R[:, 0, k, None] + d[1] * R[:, 1, k, None] + d[2] * R[:, 2, k, None]
               for k in range(3))
    with np.errstate(all="ignore"):  # z = 0 (behind or on the camera plane): masked by the caller
        xn = x / z
        yn = y / z
        u = K[:, 0, 0, None] * xn + K[:, 0, 1, None] * yn + K[:, 0, 2, None]
        v = K[:, 1, 1, None] * yn + K[:, 1, 2, None]
        dist = np.sqrt(x * x + y * y + z * z)
    return x, y, z, u, v, dist


def render_images(rig: Rig, truth: np.ndarray, rng: np.random.Generator,
                  config: WorldConfig = DEFAULT_WORLD,
                  occluders: np.ndarray | None = None) -> Images:
    """Render the blobs every camera of ``rig`` sees of the true markers (SPEC §5).

    rig : N cameras; truth : (M, 3) true marker positions, metres; rng : the render generator
    (see the module docstring for the draw order); config : ``marker_radius`` (m), ``pixel_noise``
    (px), ``dropout`` (probability), ``spurious`` (mean count per camera);
    occluders : (K, 4) spheres ``[x, y, z, r]`` in metres, or None.
    Returns :class:`Images` (B blobs in all).
    """
    truth = np.asarray(truth, dtype=float).reshape(-1, 3)
    n_mk = truth.shape[0]
    x, y, z, u, v, dist = _project_all(rig, truth)                        # (N, M) each
    with np.errstate(invalid="ignore"):
        vis = z > 0
        vis &= u >= 0
        vis &= u < rig.width.astype(np.int64)[:, None]  # in_view's int(W), int(H)
        vis &= v >= 0
        vis &= v < rig.height.astype(np.int64)[:, None]
        vis &= dist >= rig.near[:, None]
        vis &= dist <= rig.far[:, None]
    cam, mk = np.nonzero(vis)                      # camera-major, marker ids ascending
    if occluders is not None and len(occluders) and cam.size:
        spheres = np.asarray(occluders, dtype=float).reshape(-1, 4)
        keep = ~_occluded(rig.T_wc[cam], truth[mk], spheres)
        cam, mk = cam[keep], mk[keep]

    flat = cam * n_mk + mk
    z, u, v, dist = z.ravel()[flat], u.ravel()[flat], v.ravel()[flat], dist.ravel()[flat]
    rho = rig.K[cam, 0, 0] * float(config.marker_radius) / z
    return _blobs(rig, n_mk, cam, mk, u, v, rho, dist, rng, config)


def _blobs(rig: Rig, n_mk: int, cam: np.ndarray, mk: np.ndarray, u: np.ndarray, v: np.ndarray,
           rho: np.ndarray, dist: np.ndarray, rng: np.random.Generator, config: WorldConfig
           ) -> Images:
    """Steps 3–7 of the module docstring on the visible entries (camera-major, marker ids
    ascending): ``cam``, ``mk`` (P,) and their projection ``u``, ``v`` px, disc radius ``rho``
    px and distance ``dist`` m; every draw from ``rng``, in the documented order."""
    n_cam = rig.n_cameras
    stride = float(rig.width.max()) + 2.0 * float(rho.max(initial=0.0)) + 1.0
    lab = _merge(cam, u, v, rho, stride)

    # One blob per component, in order of its smallest member (camera-major).
    is_rep = lab == np.arange(lab.size)
    comp = (np.cumsum(is_rep) - 1)[lab]
    n_blob = int(is_rep.sum())
    size = np.bincount(comp, minlength=n_blob)
    bu = np.bincount(comp, weights=u, minlength=n_blob) / size
    bv = np.bincount(comp, weights=v, minlength=n_blob) / size
    b_truth = mk[is_rep].astype(np.int64)
    multi = np.flatnonzero(size[comp] > 1)           # members of merged blobs (few)
    if multi.size:
        # Per merged component: nearest member first, ties lowest marker id.
        by = multi[np.lexsort((mk[multi], dist[multi], comp[multi]))]
        head = np.r_[True, comp[by[1:]] != comp[by[:-1]]]
        b_truth[comp[by[head]]] = mk[by[head]]
    b_cam = cam[is_rep]
    W = rig.width.astype(float)
    H = rig.height.astype(float)

    noise = rng.normal(0.0, float(config.pixel_noise), (n_blob, 2))
    kept = rng.random(n_blob) >= float(config.dropout)
    n_sp = rng.poisson(float(config.spurious), n_cam)
    sp_cam = np.repeat(np.arange(n_cam), n_sp)
    sp_wh = np.stack([W[sp_cam], H[sp_cam]], axis=1)
    sp_uv = np.minimum(rng.random((sp_cam.size, 2)) * sp_wh, np.nextafter(sp_wh, 0.0))

    bw, bh = W[b_cam], H[b_cam]
    cu = np.clip(bu + noise[:, 0], 0.0, np.nextafter(bw, 0.0))
    cv = np.clip(bv + noise[:, 1], 0.0, np.nextafter(bh, 0.0))
    all_cam = np.concatenate([b_cam[kept], sp_cam])
    all_uv = np.concatenate([np.stack([cu[kept], cv[kept]], axis=1), sp_uv])
    all_truth = np.concatenate([b_truth[kept], np.full(sp_cam.size, -1, dtype=np.int64)])
    shuffle = rng.random(all_cam.size)
    # By camera, random within a camera: 2c + key < 2(c + 1) even after rounding: cameras never mix.
    order = np.argsort(2.0 * all_cam + shuffle, kind="stable")

    observed = np.zeros((n_cam, n_mk), dtype=bool)
    observed[b_cam[kept], b_truth[kept]] = True
    offsets = np.zeros(n_cam + 1, dtype=np.int64)
    np.cumsum(np.bincount(all_cam, minlength=n_cam), out=offsets[1:])
    return Images(centroids=all_uv[order].reshape(-1, 2), offsets=offsets,
                  truth=all_truth[order], observed=observed)
