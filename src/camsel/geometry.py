"""Camera geometry shared by every role (SPEC §2, §3).

Conventions (SPEC §2): metres, radians; world frame at a corner of the capture volume.
A camera pose is ``R_wc`` (3×3, columns = camera x, y, z axes in world) and ``T_wc`` (camera centre
in world). World → camera: ``P_c = R_wcᵀ (P_w − T_wc)``. The optical axis is camera +z, whose world
direction is ``R_wc[:, 2]``. Intrinsics ``K = [[f, 0, cx], [0, f, cy], [0, 0, 1]]``.

Every transform here is written as explicit element-wise sums (no ``einsum``/BLAS) so that one
camera computed alone and the same camera computed inside a batch give bit-identical results: the
in-process simulation and the distributed camera nodes must agree exactly (SPEC §2, determinism).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HALF_ANGLE = np.pi / 6  # θ*, half of the full field of view π/3 (SPEC §2)


def listed(texts: list[str], most: int = 10) -> str:
    """``a, b, c and 17 more``: at most ``most`` of ``texts``, and how many were left out (output
    for people never cuts a list silently)."""
    return ", ".join(texts[:most]) + (f" and {len(texts) - most} more" if len(texts) > most else "")


def default_camera_name(j: int) -> str:
    """The name of camera ``j`` in a rig whose cameras have none."""
    return f"cam{j}"


@dataclass(frozen=True, eq=False)
class Rig:
    """A calibrated camera rig inside a box-shaped capture volume (SPEC §3).

    Attributes
    ----------
    volume : (3,) float64, metres — extent of the capture volume from its min corner ``origin``.
    voxel : float — voxel edge d in metres (SPEC §2).
    K : (N, 3, 3) float64 — intrinsics, pixels.
    R_wc : (N, 3, 3) float64 — camera axes in world (columns x, y, z).
    T_wc : (N, 3) float64 — camera centres in world, metres.
    width, height : (N,) int64 — image size in pixels.
    near, far : (N,) float64 — depth range of the view test, metres (distance ‖P_c‖).
    origin : (3,) float64, metres — the volume's min corner in world (default 0: SPEC §2's world
    frame at a corner of the volume; a real calibration's world frame need not be).
    names : () or (N,) str — each camera's name or serial, as a calibration gives it; () when it
    has none (a generated rig), and then camera j is called ``cam<j>`` (:meth:`camera_name`).
    Camera ids are 0..N−1 in array order.
    """

    volume: np.ndarray
    voxel: float
    K: np.ndarray
    R_wc: np.ndarray
    T_wc: np.ndarray
    width: np.ndarray
    height: np.ndarray
    near: np.ndarray
    far: np.ndarray
    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))
    names: tuple[str, ...] = ()

    def camera_name(self, j: int) -> str:
        """Camera ``j``'s name: the calibration's, or ``cam<j>``."""
        return self.names[j] if self.names else default_camera_name(j)

    def camera_label(self, j: int) -> str:
        """``3 (cam088)``: id and calibration name for output, or the id alone when unnamed."""
        return f"{j} ({self.names[j]})" if self.names else str(j)

    def camera_labels(self, ids: np.ndarray | list[int], most: int = 10) -> str:
        """``ids`` as a comma-separated list of :meth:`camera_label`, at most ``most`` of them and
        then how many more."""
        return listed([self.camera_label(int(j)) for j in ids], most)

    @property
    def camera_names(self) -> list[str]:
        """(N,) every camera's :meth:`camera_name`."""
        return [self.camera_name(j) for j in range(self.n_cameras)]

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lo, hi) (3,) corners of the capture volume in world, metres."""
        return self.origin, self.origin + self.volume

    @property
    def n_cameras(self) -> int:
        return int(self.K.shape[0])

    @property
    def optical_axes(self) -> np.ndarray:
        """(N, 3) world direction u_z of each optical axis (SPEC §7)."""
        return self.R_wc[:, :, 2]

    @property
    def focal(self) -> np.ndarray:
        """(N,) focal length f in pixels."""
        return self.K[:, 0, 0]

    def subset(self, ids: np.ndarray | list[int]) -> Rig:
        """The rig restricted to cameras ``ids`` (renumbered 0..len(ids)−1)."""
        ids = np.asarray(ids, dtype=np.int64)
        return Rig(self.volume, self.voxel, self.K[ids], self.R_wc[ids], self.T_wc[ids],
                   self.width[ids], self.height[ids], self.near[ids], self.far[ids], self.origin,
                   tuple(self.names[i] for i in ids) if self.names else ())

    def same_as(self, other: Rig) -> bool:
        """Bit-exact equality of every field."""
        return all(np.array_equal(getattr(self, f), getattr(other, f)) for f in
                   ("volume", "K", "R_wc", "T_wc", "width", "height", "near", "far", "origin")) \
            and self.voxel == other.voxel and self.camera_names == other.camera_names


def focal_for(width: float, half_angle: float = HALF_ANGLE) -> float:
    """f = (W/2) / tan(θ*), so that the pyramid test and the image bounds agree (SPEC §2)."""
    return float((width / 2.0) / np.tan(half_angle))


def square_intrinsics(width: int, height: int, half_angle: float = HALF_ANGLE) -> np.ndarray:
    """(3, 3) K of a generated camera: square pixels, principal point at the image centre."""
    f = focal_for(width, half_angle)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(centre: np.ndarray, target: np.ndarray, up: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) R_wc of a camera at ``centre`` whose +z axis points at ``target``.

    The camera x axis is horizontal (perpendicular to ``up``, default world +z); when the view
    direction is parallel to ``up`` the world x axis is used to break the tie.
    """
    z = np.asarray(target, float) - np.asarray(centre, float)
    z = z / np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if up is None else np.asarray(up, float)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def world_to_camera(points: np.ndarray, R_wc: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """P_c = R_wcᵀ (P_w − T_wc) for one camera.

    points : (M, 3) world points; R_wc : (3, 3); T_wc : (3,). Returns (M, 3) camera coordinates.
    """
    d = np.asarray(points, float) - T_wc
    R = R_wc
    # Column k of R is camera axis k in world, so coordinate k is d · R[:, k].
    x = d[:, 0] * R[0, 0] + d[:, 1] * R[1, 0] + d[:, 2] * R[2, 0]
    y = d[:, 0] * R[0, 1] + d[:, 1] * R[1, 1] + d[:, 2] * R[2, 1]
    z = d[:, 0] * R[0, 2] + d[:, 1] * R[1, 2] + d[:, 2] * R[2, 2]
    return np.stack([x, y, z], axis=-1)


def world_to_cameras(points: np.ndarray, R_wc: np.ndarray, T_wc: np.ndarray) -> np.ndarray:
    """Batched :func:`world_to_camera`: points (M, 3), R_wc (N, 3, 3), T_wc (N, 3) → (N, M, 3).

    Bit-identical to calling :func:`world_to_camera` per camera.
    """
    d = np.asarray(points, float)[None, :, :] - T_wc[:, None, :]
    R = R_wc[:, None, :, :]
    out = np.empty(d.shape)
    for k in range(3):  # three axes, not a loop over data
        out[..., k] = d[..., 0] * R[..., 0, k] + d[..., 1] * R[..., 1, k] + d[..., 2] * R[..., 2, k]
    return out


def project(P_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of camera-frame points (..., 3) with K (3, 3) → pixels (..., 2).

    u = f·x/z + cx, v = f·y/z + cy (K's skew term K[0, 1] is honoured for imported calibrations).
    Points with z ≤ 0 give meaningless pixels; mask them with :func:`in_view`.
    """
    z = P_c[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        xn = P_c[..., 0] / z
        yn = P_c[..., 1] / z
    u = K[0, 0] * xn + K[0, 1] * yn + K[0, 2]
    v = K[1, 1] * yn + K[1, 2]
    return np.stack([u, v], axis=-1)


def in_view(P_c: np.ndarray, K: np.ndarray, width: int, height: int,
            near: float, far: float) -> np.ndarray:
    """General view test of SPEC §2 for camera-frame points (..., 3) → bool (...).

    z_c > 0, the projection lies in [0, W) × [0, H), and near ≤ ‖P_c‖ ≤ far.
    For generated square cameras (:func:`square_intrinsics`) this equals :func:`in_fov_angles`
    except on the measure-zero far image edge u = W (half-open interval).
    """
    z = P_c[..., 2]
    uv = project(P_c, K)
    dist = np.sqrt(P_c[..., 0] ** 2 + P_c[..., 1] ** 2 + z ** 2)
    with np.errstate(invalid="ignore"):
        return ((z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < width)
                & (uv[..., 1] >= 0) & (uv[..., 1] < height) & (dist >= near) & (dist <= far))


def in_fov_angles(P_c: np.ndarray, half_angle: float, near: float, far: float) -> np.ndarray:
    """The report's pyramid test (SPEC §2) for camera-frame points (..., 3) → bool (...).

    z_c > 0, arccos(z/‖(x, z)‖) ≤ θ*, arccos(z/‖(y, z)‖) ≤ θ*, near ≤ ‖P_c‖ ≤ far.
    """
    x, y, z = P_c[..., 0], P_c[..., 1], P_c[..., 2]
    with np.errstate(invalid="ignore", divide="ignore"):
        txz = np.arccos(np.clip(z / np.hypot(x, z), -1.0, 1.0))
        tyz = np.arccos(np.clip(z / np.hypot(y, z), -1.0, 1.0))
    dist = np.sqrt(x ** 2 + y ** 2 + z ** 2)
    return (z > 0) & (txz <= half_angle) & (tyz <= half_angle) & (dist >= near) & (dist <= far)


def voxel_centroids(volume: np.ndarray, voxel: float, origin: np.ndarray | None = None
                    ) -> np.ndarray:
    """(V, 3) centroids o + ((a+½)d, (b+½)d, (c+½)d) of the voxel grid, C order over (a, b, c)
    (SPEC §2), o = ``origin`` (default 0: the volume's min corner at the world origin).

    The grid has floor(volume/d + 1e-9) voxels per axis; voxel (a, b, c) has flat index
    (a·nb + b)·nc + c.
    """
    axes = voxel_axes(volume, voxel, origin)
    a, b, c = np.meshgrid(*axes, indexing="ij")
    return np.stack([a.ravel(), b.ravel(), c.ravel()], axis=1)


def voxel_axes(volume: np.ndarray, voxel: float, origin: np.ndarray | None = None
               ) -> list[np.ndarray]:
    """Per-axis centroid coordinates o_k + (i+½)d of the voxel grid (the columns of
    :func:`voxel_centroids`); with o = 0 the same bits as without an origin."""
    o = np.zeros(3) if origin is None else np.asarray(origin, float)
    return [o[i] + (np.arange(k) + 0.5) * voxel for i, k in enumerate(grid_shape(volume, voxel))]


def grid_shape(volume: np.ndarray, voxel: float) -> tuple[int, int, int]:
    """Voxels per axis of the partition of ``volume`` with edge ``voxel``."""
    n = np.floor(np.asarray(volume, float) / voxel + 1e-9).astype(int)
    return int(n[0]), int(n[1]), int(n[2])


def axis_sines(axes: np.ndarray) -> np.ndarray:
    """|sin θ_jk| for θ_jk = arccos(u_zj · u_zk) (SPEC §7); axes (N, 3) unit → (N, N).

    The dot product is an explicit element-wise sum so |sin θ_jk| == |sin θ_kj| bit for bit and a
    single row computed alone equals the same row of the matrix.
    """
    a = np.asarray(axes, float)
    dots = a[:, None, 0] * a[None, :, 0] + a[:, None, 1] * a[None, :, 1] + a[:, None, 2] * a[None, :, 2]
    return np.abs(np.sin(np.arccos(np.clip(dots, -1.0, 1.0))))


def axis_sines_row(axes: np.ndarray, j: int) -> np.ndarray:
    """Row j of :func:`axis_sines` without building the matrix: (N,)."""
    a = np.asarray(axes, float)
    u = a[j]
    dots = u[0] * a[:, 0] + u[1] * a[:, 1] + u[2] * a[:, 2]
    return np.abs(np.sin(np.arccos(np.clip(dots, -1.0, 1.0))))
