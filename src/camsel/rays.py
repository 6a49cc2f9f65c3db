"""Rays and their triangulation: the geometry of real reconstruction (SPEC §2, §9b).

A *ray* is a blob back-projected through its camera's calibration: it starts at the camera centre
T_wc and points along R_wc · K⁻¹ (u, v, 1)ᵀ, normalised (SPEC §2: camera +z is the optical axis,
pixel = (K P_c)[:2] / (K P_c)[2], pinhole, no distortion). Everything here is a pure function on
numpy arrays of all the rays of one frame, so the offline run and a coordinator can call it alike.

Noise model (what the gates and the weights assume): a centroid's error is isotropic Gaussian with
std σ_px pixels, so a ray's direction errs by σ = σ_px / f radians per axis, and at distance ρ along
the ray the ray misses the true point by σ·ρ metres per axis.

Triangulation is the linear least squares over rays: X minimises Σ_i w_i ‖(I − d_i d_iᵀ)(X − o_i)‖²,
i.e. A X = b with A = Σ w_i (I − d_i d_iᵀ) and b = Σ w_i (I − d_i d_iᵀ) o_i. With w_i = 1/(σ_i ρ_i)²
this is the maximum-likelihood point for the noise model above (to first order) and A⁻¹ is its
covariance (m²). A ray joins a point by adding its terms to (A, b). For 2 rays with equal weights
the solution is the midpoint of their closest approach.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from camsel.geometry import Rig

# Gates (one-sided tail 6.3e-5 of a Gaussian = 4 σ in 1-D; the same tail in 2-D and 3-D).
GATE_1D = 4.0
GATE_2D = float(np.sqrt(-2.0 * np.log(6.334e-5)))  # √χ²₂ at the 4σ tail ≈ 4.40
GATE_3D2 = 26.9                                    # χ²₃ at the same tail (squared distance)
MIN_SIN = 0.05            # two rays (or a ray and a baseline) within ~3° are too ill-posed to use
FLOOR_PX = 0.05           # px: the centroid error the gates assume at least (σ_px = 0 stays usable)
MARKER_RADIUS = 0.02      # m: default marker radius (SPEC §5)
_EYE = np.eye(3)[None, :, :]


@dataclass(frozen=True, eq=False)
class Rays:
    """All rays of one frame, cameras concatenated in camera order (SPEC §9b).

    origin : (B, 3) float64, m — camera centre of each ray (world).
    direction : (B, 3) float64 — unit direction in world.
    uv : (B, 2) float64, px — the blob centroid the ray comes from.
    camera : (B,) int64 — camera id; offsets : (N+1,) int64, camera j's rays are
        ``offsets[j]:offsets[j+1]`` (the blob order the camera received).
    sigma : (B,) float64, rad — angular std of the ray (σ_px / f of its camera, SPEC §2).
    rig : the calibration and volume (to project points back, to test the view).
    sigma_px : float — the centroid std the gates use (≥ FLOOR_PX).
    marker_radius : float, m — the markers' radius (no two markers are closer than twice it; a
        blob within its image may have swallowed another marker's, SPEC §5).
    """

    origin: np.ndarray
    direction: np.ndarray
    uv: np.ndarray
    camera: np.ndarray
    offsets: np.ndarray
    sigma: np.ndarray
    rig: Rig
    sigma_px: float
    marker_radius: float = MARKER_RADIUS

    @property
    def n_rays(self) -> int:
        return int(self.camera.size)

    @property
    def n_cameras(self) -> int:
        return int(self.offsets.size - 1)


def back_project(rig: Rig, centroids: np.ndarray, offsets: np.ndarray, pixel_noise: float,
                 marker_radius: float = MARKER_RADIUS) -> Rays:
    """The rays of every blob of a frame (SPEC §2 inverted).

    rig : the N cameras' calibration; centroids : (B, 2) px, cameras concatenated, camera j's
    rows ``offsets[j]:offsets[j+1]`` ((N+1,) int64); pixel_noise : the centroid std in px
    (floored at FLOOR_PX for the gates); marker_radius : m.
    """
    offsets = np.asarray(offsets, dtype=np.int64)
    uv = np.asarray(centroids, dtype=float).reshape(-1, 2)
    cam = np.repeat(np.arange(offsets.size - 1), np.diff(offsets))
    Kc = rig.K[cam]
    yn = (uv[:, 1] - Kc[:, 1, 2]) / Kc[:, 1, 1]
    xn = (uv[:, 0] - Kc[:, 0, 2] - Kc[:, 0, 1] * yn) / Kc[:, 0, 0]
    R = rig.R_wc[cam]
    d = R[:, :, 0] * xn[:, None] + R[:, :, 1] * yn[:, None] + R[:, :, 2]
    d /= np.sqrt(dot3(d, d))[:, None]
    spx = max(float(pixel_noise), FLOOR_PX)
    return Rays(origin=rig.T_wc[cam], direction=d, uv=uv, camera=cam, offsets=offsets,
                sigma=spx / Kc[:, 0, 0], rig=rig, sigma_px=spx, marker_radius=float(marker_radius))


def dot3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a · b of (P, 3) arrays (column sums: a reduction over a length-3 axis is slow)."""
    return a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1] + a[:, 2] * b[:, 2]


def matvec3(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(P, 3) products M[p] @ v[p] of (P, 3, 3) and (P, 3) arrays."""
    return np.einsum("pij,pj->pi", M, v)


def closest_approach(o1: np.ndarray, d1: np.ndarray, o2: np.ndarray, d2: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Closest approach of ray pairs o1 + s d1 and o2 + t d2 (all (P, 3), d unit).

    Returns s, t (P,) in m along each ray, dist (P,) m between the two closest points and
    sin² (P,) of the angle between the rays (0 for parallel rays: s, t are then not finite).
    """
    w = o1 - o2
    b = dot3(d1, d2)
    dw = dot3(d1, w)
    ew = dot3(d2, w)
    den = 1.0 - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * ew - dw) / den
        t = (ew - b * dw) / den
    gap = w + s[:, None] * d1 - t[:, None] * d2
    return s, t, np.sqrt(dot3(gap, gap)), den


def normal_terms(origin: np.ndarray, direction: np.ndarray, weight: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Each ray's terms of the normal equations: (P, 3, 3) w (I − d dᵀ) and (P, 3) w (I − d dᵀ) o."""
    A = projectors(direction)
    A *= np.asarray(weight, float)[:, None, None]
    return A, np.einsum("pij,pj->pi", A, origin)


def projectors(direction: np.ndarray) -> np.ndarray:
    """(P, 3, 3) I − d dᵀ of unit directions (P, 3): the projection across each ray."""
    d = direction
    return _EYE - d[:, :, None] * d[:, None, :]


def inv_sym3(A: np.ndarray) -> np.ndarray:
    """(P, 3, 3) inverses of symmetric 3 × 3 matrices (adjugate over determinant: element-wise,
    several times faster than LAPACK's batched inverse at these sizes)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 1], A[:, 1, 2], A[:, 2, 2]
    out = np.empty((A.shape[0], 3, 3))
    o = out.reshape(-1, 9)  # the cofactors written in place (no stack of nine columns)
    np.subtract(d * f, e * e, out=o[:, 0])
    np.subtract(c * e, b * f, out=o[:, 1])
    np.subtract(b * e, c * d, out=o[:, 2])
    np.subtract(a * f, c * c, out=o[:, 4])
    np.subtract(b * c, a * e, out=o[:, 5])
    np.subtract(a * d, b * b, out=o[:, 8])
    o[:, 3], o[:, 6], o[:, 7] = o[:, 1], o[:, 2], o[:, 5]
    det = a * o[:, 0] + b * o[:, 1] + c * o[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        out /= det[:, None, None]
    return out


def solve_points(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(P, 3) solutions of the symmetric (P, 3, 3) systems A X = b."""
    Ai = inv_sym3(A)
    return matvec3(Ai, b)


def triangulate(origin: np.ndarray, direction: np.ndarray, sigma: np.ndarray,
                point: np.ndarray, n_points: int) -> np.ndarray:
    """Least-squares points from groups of rays (module docstring).

    origin, direction : (R, 3) rays; sigma : (R,) rad; point : (R,) int64 in [0, n_points), the
    point each ray belongs to (every point needs ≥ 2 non-parallel rays). Two passes: equal weights
    1/σ², then w = 1/(σ ρ)² with ρ the distance from each ray's origin to the first solution.
    Returns (n_points, 3) m.
    """
    X = np.zeros((n_points, 3))
    w = 1.0 / sigma ** 2
    for _ in range(2):
        A, b = normal_terms(origin, direction, w)
        As = np.zeros((n_points, 3, 3))
        bs = np.zeros((n_points, 3))
        np.add.at(As, point, A)
        np.add.at(bs, point, b)
        X = solve_points(As, bs)
        g = X[point] - origin
        rho2 = dot3(g, g)
        w = 1.0 / (sigma ** 2 * rho2)
    return X


def point_residuals(rays: Rays, ray_point: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(P,) m: the RMS distance from each point (P, 3) to its rays (``ray_point`` (B,), the point
    of each ray, −1 none) — the residual a C3D file stores with a point (the offline run's and
    the coordinator's points alike)."""
    sel = np.flatnonzero(ray_point >= 0)
    p = ray_point[sel]
    g = points[p] - rays.origin[sel]
    along = dot3(g, rays.direction[sel])
    miss = g - along[:, None] * rays.direction[sel]
    n = np.bincount(p, minlength=points.shape[0])
    sq = np.bincount(p, weights=dot3(miss, miss), minlength=points.shape[0])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.sqrt(np.where(n > 0, sq / np.maximum(n, 1), 0.0))
