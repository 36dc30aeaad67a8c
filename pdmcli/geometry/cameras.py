"""Perspective cameras for both dataset conventions (ShapeNet-R2N2 NDC and Pix3D screen space).

Convention, stated once for the whole project
---------------------------------------------
* Column vectors. A camera maps object points ``X`` to camera coordinates ``X_cam = R @ X + T``. In batched
  code that is ``X_cam = X @ R.transpose(-1, -2) + T[..., None, :]``.
* The camera frame is OpenCV's: x right, y down, z forward (points in front have ``z > 0``).
* Pixels: ``u = K[0,0] x/z + K[0,1] y/z + K[0,2]``, ``v = K[1,1] y/z + K[1,2]`` with the origin at the image's
  top-left corner and continuous coordinates: pixel ``(row i, col j)`` covers ``[j, j+1) x [i, i+1)``, so its
  centre is ``(j + 0.5, i + 0.5)``. ``image_size`` is ``(H, W)``.
* ``R`` is the linear part of the object-to-camera map. It is a rotation until a point-cloud normalisation is
  folded in (:meth:`Camera.fold_normalization`), after which it is a rotation times a scalar; projection and
  visibility are unaffected, depth is scaled.

R2N2 (docs/design.md §2) renders with an OpenGL camera (x right, y up, looking down -z) and an NDC focal length
``35/16 = 2.1875``; :func:`r2n2_extrinsics_gl` returns that camera's R, T exactly as the Mesh R-CNN /
PyTorch3D R2N2 construction (test vectors in ``tests/data/r2n2_cameras.json``), and
:func:`camera_from_r2n2` converts them to the frame above (``diag(1, -1, -1)``). Pix3D's annotations use a
camera frame with x left, y up, z forward (as read by Mesh R-CNN); :func:`camera_from_pix3d` converts it with
``diag(-1, -1, 1)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, NamedTuple, Sequence

import numpy as np
import torch

#: NDC focal length of the R2N2 renders: a 35 mm lens on a 32 mm sensor, f_ndc = 35 / (32 / 2).
R2N2_FOCAL_NDC = 35.0 / 16.0
#: R2N2 camera distance = distance ratio (metadata column 4) x this.
R2N2_DISTANCE_SCALE = 1.75
#: Pix3D's focal_length is in mm on a sensor this wide.
PIX3D_SENSOR_WIDTH_MM = 32.0

_GL_TO_CV = np.diag([1.0, -1.0, -1.0])
_PIX3D_TO_CV = np.diag([-1.0, -1.0, 1.0])


class Projection(NamedTuple):
    """Result of :meth:`Camera.project`.

    uv: (B, N, 2) pixel coordinates (u right, v down), continuous, origin at the top-left corner.
    depth: (B, N) camera-space z; > 0 in front of the camera.
    """

    uv: torch.Tensor
    depth: torch.Tensor


@dataclass(frozen=True)
class Camera:
    """A batch of pinhole cameras sharing one image size.

    R: (B, 3, 3) object-to-camera linear map. T: (B, 3) translation. K: (B, 3, 3) pixel intrinsics.
    image_size: (H, W) of the image the intrinsics refer to.
    """

    R: torch.Tensor
    T: torch.Tensor
    K: torch.Tensor
    image_size: tuple[int, int]

    def __post_init__(self) -> None:
        R, T, K = self.R, self.T, self.K
        if R.ndim != 3 or R.shape[-2:] != (3, 3):
            raise ValueError(f"Camera.R must be (B, 3, 3), got {tuple(R.shape)}")
        if T.shape != (R.shape[0], 3):
            raise ValueError(f"Camera.T must be (B, 3) with B={R.shape[0]}, got {tuple(T.shape)}")
        if K.shape != R.shape:
            raise ValueError(f"Camera.K must be (B, 3, 3) with B={R.shape[0]}, got {tuple(K.shape)}")
        if len(self.image_size) != 2 or min(self.image_size) <= 0:
            raise ValueError(f"Camera.image_size must be (H, W) > 0, got {self.image_size}")

    # ------------------------------------------------------------------ construction helpers
    @staticmethod
    def from_numpy(R: np.ndarray, T: np.ndarray, K: np.ndarray, image_size: Sequence[int],
                   dtype: torch.dtype = torch.float32) -> "Camera":
        """Build from unbatched (3,3)/(3,) or batched (B,3,3)/(B,3) arrays."""
        R = torch.as_tensor(np.asarray(R), dtype=dtype)
        T = torch.as_tensor(np.asarray(T), dtype=dtype)
        K = torch.as_tensor(np.asarray(K), dtype=dtype)
        if R.ndim == 2:
            R, T, K = R[None], T[None], K[None]
        return Camera(R, T, K, (int(image_size[0]), int(image_size[1])))

    @staticmethod
    def from_ndc(R: torch.Tensor, T: torch.Tensor, focal_ndc: float, image_size: Sequence[int],
                 principal_ndc: tuple[float, float] = (0.0, 0.0)) -> "Camera":
        """Cameras given in NDC (x, y in [-1, 1] across a square image; ``x_ndc = f X / Z`` with X right and
        Y down here) expressed as pixel intrinsics for ``image_size``. R: (B,3,3), T: (B,3) in the CV frame."""
        H, W = int(image_size[0]), int(image_size[1])
        B = R.shape[0]
        K = torch.zeros(B, 3, 3, dtype=R.dtype, device=R.device)
        K[:, 0, 0] = focal_ndc * W / 2.0
        K[:, 1, 1] = focal_ndc * H / 2.0
        K[:, 0, 2] = (principal_ndc[0] + 1.0) * W / 2.0
        K[:, 1, 2] = (principal_ndc[1] + 1.0) * H / 2.0
        K[:, 2, 2] = 1.0
        return Camera(R, T, K, (H, W))

    def to_dict(self) -> dict[str, np.ndarray]:
        """Arrays for storage (e.g. in an npz): R (B,3,3), T (B,3), K (B,3,3), image_size (2,)."""
        return {"R": self.R.detach().cpu().numpy(), "T": self.T.detach().cpu().numpy(),
                "K": self.K.detach().cpu().numpy(), "image_size": np.asarray(self.image_size, dtype=np.int64)}

    @staticmethod
    def from_dict(d: Mapping[str, Any], dtype: torch.dtype = torch.float32) -> "Camera":
        """Inverse of :meth:`to_dict`."""
        size = np.asarray(d["image_size"]).reshape(-1)
        return Camera.from_numpy(d["R"], d["T"], d["K"], (int(size[0]), int(size[1])), dtype=dtype)

    @staticmethod
    def stack(cameras: Sequence["Camera"]) -> "Camera":
        """Concatenate cameras with the same image size along the batch axis."""
        if not cameras:
            raise ValueError("Camera.stack needs at least one camera")
        sizes = {c.image_size for c in cameras}
        if len(sizes) != 1:
            raise ValueError(f"Camera.stack needs one image size, got {sorted(sizes)}")
        return Camera(torch.cat([c.R for c in cameras]), torch.cat([c.T for c in cameras]),
                      torch.cat([c.K for c in cameras]), cameras[0].image_size)

    # ------------------------------------------------------------------ tensor plumbing
    @property
    def batch_size(self) -> int:
        return self.R.shape[0]

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None, *,
           non_blocking: bool = False) -> "Camera":
        """The cameras on ``device`` / in ``dtype``; ``non_blocking`` as for ``Tensor.to`` (from pinned memory,
        :meth:`pin_memory`, a host-to-GPU copy is then queued instead of waited for)."""
        return Camera(*(t.to(device=device, dtype=dtype, non_blocking=non_blocking) for t in (self.R, self.T, self.K)),
                      self.image_size)

    def pin_memory(self) -> "Camera":
        """The cameras in page-locked host memory (what a DataLoader with ``pin_memory=True`` calls)."""
        return Camera(self.R.pin_memory(), self.T.pin_memory(), self.K.pin_memory(), self.image_size)

    def __getitem__(self, idx: Any) -> "Camera":
        """Select cameras along the batch axis (an int keeps the batch dimension)."""
        if isinstance(idx, int):
            idx = slice(idx, idx + 1) if idx != -1 else slice(-1, None)
        return Camera(self.R[idx], self.T[idx], self.K[idx], self.image_size)

    # ------------------------------------------------------------------ geometry
    def to_camera_frame(self, points: torch.Tensor, *, elementwise: bool = False) -> torch.Tensor:
        """points: (B, N, 3) object coordinates -> (B, N, 3) camera coordinates.

        elementwise: form ``sum_j R_ij X_j`` with element-wise products instead of a matmul, so that the result
        is full float32 even where float32 matmuls run in TF32 (CUDA with TF32 enabled: a 10-bit mantissa)."""
        self._check_points(points)
        R, T = self.R.to(points.dtype), self.T[:, None, :].to(points.dtype)
        if elementwise:
            return (points[..., None, :] * R[:, None]).sum(-1) + T          # (B, N, 1, 3) * (B, 1, 3, 3)
        return points @ R.transpose(-1, -2) + T

    def project(self, points: torch.Tensor, eps: float = 1e-8, *, elementwise: bool = False) -> Projection:
        """points: (B, N, 3) -> Projection(uv (B, N, 2) pixels, depth (B, N)).

        Points at or behind the camera (depth <= eps) get finite but meaningless uv; callers mask them with
        ``depth > 0``. Differentiable in the points and the camera parameters. elementwise: see
        :meth:`to_camera_frame`.
        """
        cam = self.to_camera_frame(points, elementwise=elementwise)
        z = cam[..., 2]
        z_safe = torch.where(z.abs() > eps, z, eps)
        xy = cam[..., :2] / z_safe[..., None]
        K = self.K.to(points.dtype)
        # u = K00 x + K01 y + K02, v = K11 y + K12 (K10 is not used: triu zeroes it, and 0 x + K11 y is K11 y
        # exactly): both rows at once, in a few ops (this runs at every network call).
        uv = (xy[..., None, :] * torch.triu(K[:, :2, :2])[:, None]).sum(-1) + K[:, None, :2, 2]
        return Projection(uv, z)

    def fold_normalization(self, mean: torch.Tensor | np.ndarray | Sequence[float],
                           scale: torch.Tensor | np.ndarray | float) -> "Camera":
        """Return the camera that sees *normalised* points ``p_n = (p - mean) / scale`` where this one saw p.

        mean: (3,) or (B, 3); scale: scalar or (B,). ``X_cam = R (scale p_n + mean) + T``.
        """
        mean_t = torch.as_tensor(np.asarray(mean) if not torch.is_tensor(mean) else mean, dtype=self.R.dtype,
                                 device=self.R.device).reshape(-1, 3).expand(self.batch_size, 3)
        scale_t = torch.as_tensor(np.asarray(scale) if not torch.is_tensor(scale) else scale,
                                  dtype=self.R.dtype, device=self.R.device).reshape(-1).expand(self.batch_size)
        R = self.R * scale_t[:, None, None]
        T = (self.R @ mean_t[..., None])[..., 0] + self.T
        return Camera(R, T, self.K, self.image_size)

    def crop_resize(self, x0: float, y0: float, side: float, out_size: int) -> "Camera":
        """Intrinsics after cropping the square ``[x0, x0+side) x [y0, y0+side)`` (pixels, may extend past the
        image: padding) and resizing it to ``out_size`` x ``out_size``: K' = A K with
        A = [[s, 0, -s x0], [0, s, -s y0], [0, 0, 1]], s = out_size / side."""
        if side <= 0 or out_size <= 0:
            raise ValueError(f"crop side and out_size must be > 0, got {side}, {out_size}")
        s = out_size / side
        A = torch.tensor([[s, 0.0, -s * x0], [0.0, s, -s * y0], [0.0, 0.0, 1.0]], dtype=self.K.dtype,
                         device=self.K.device)
        return Camera(self.R, self.T, A @ self.K, (int(out_size), int(out_size)))

    def resize(self, out_size: Sequence[int]) -> "Camera":
        """Intrinsics for the same view shown at another resolution ``(H, W)``."""
        H, W = self.image_size
        h2, w2 = int(out_size[0]), int(out_size[1])
        S = torch.diag(torch.tensor([w2 / W, h2 / H, 1.0], dtype=self.K.dtype, device=self.K.device))
        return Camera(self.R, self.T, S @ self.K, (h2, w2))

    def centers(self) -> torch.Tensor:
        """(B, 3) camera centres in object coordinates: -R^{-1} T."""
        return -torch.linalg.solve(self.R, self.T[..., None])[..., 0]

    @staticmethod
    def _check_points(points: torch.Tensor) -> None:
        if points.ndim != 3 or points.shape[-1] != 3:
            raise ValueError(f"points must be (B, N, 3), got {tuple(points.shape)}")


# ---------------------------------------------------------------------------------------------- R2N2
def r2n2_extrinsics_gl(azimuth_deg: float, elevation_deg: float, distance: float) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R (3,3), T (3,) of an R2N2 render in the OpenGL frame (x right, y up, looking down -z).

    The camera sits at ``distance * (cos(el) cos(az), sin(el), cos(el) sin(az))`` in the ShapeNet v1 object frame
    (y up) and looks at the origin with up +y. This equals the Mesh R-CNN / PyTorch3D ``compute_extrinsic_matrix``
    followed by its Blender axis fix-up (checked against ``tests/data/r2n2_cameras.json``).
    """
    az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
    center = distance * np.array([math.cos(el) * math.cos(az), math.sin(el), math.cos(el) * math.sin(az)])
    back = center / np.linalg.norm(center)  # camera +z (OpenGL looks down -z)
    up_world = np.array([0.0, 1.0, 0.0])
    right = np.cross(up_world, back)
    n = np.linalg.norm(right)
    if n < 1e-9:  # looking straight down or up: any right vector orthogonal to the view works
        right = np.array([0.0, 0.0, -1.0])
    else:
        right = right / n
    up = np.cross(back, right)
    R = np.stack([right, up, back])
    T = -R @ center
    return R, T


def camera_from_r2n2(azimuth_deg: float, elevation_deg: float, distance_ratio: float, *,
                     image_size: int = 224, focal_ndc: float = R2N2_FOCAL_NDC,
                     distance_scale: float = R2N2_DISTANCE_SCALE, dtype: torch.dtype = torch.float32) -> Camera:
    """The camera of one R2N2 metadata row (azimuth, elevation, _, distance ratio, _), for a square image of
    ``image_size`` pixels (the renders are 137 px; the camera is resolution independent in NDC)."""
    R_gl, T_gl = r2n2_extrinsics_gl(azimuth_deg, elevation_deg, distance_ratio * distance_scale)
    R = torch.as_tensor(_GL_TO_CV @ R_gl, dtype=dtype)[None]
    T = torch.as_tensor(_GL_TO_CV @ T_gl, dtype=dtype)[None]
    return Camera.from_ndc(R, T, focal_ndc, (image_size, image_size))


# ---------------------------------------------------------------------------------------------- Pix3D
class SquareCrop(NamedTuple):
    """A square crop in pixels of the original image: corner (x0, y0), side length, output size."""

    x0: float
    y0: float
    side: float
    out_size: int


def pix3d_square_crop(bbox: Sequence[float], out_size: int = 224) -> SquareCrop:
    """docs/design.md §2: a square centred on bbox [x0, y0, x1, y1] with side max(w, h) (padded where it leaves the
    image), resized to ``out_size``."""
    x0, y0, x1, y1 = (float(v) for v in bbox)
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"bbox must satisfy x1 > x0 and y1 > y0, got {list(bbox)}")
    side = max(x1 - x0, y1 - y0)
    cx, cy = (x0 + x1) / 2.0, (y0 + y1) / 2.0
    return SquareCrop(cx - side / 2.0, cy - side / 2.0, side, int(out_size))


def pix3d_intrinsics(focal_length_mm: float, img_size: Sequence[float]) -> np.ndarray:
    """K (3,3) of a Pix3D photo: f = focal_length * w / 32, principal point at the image centre."""
    w, h = float(img_size[0]), float(img_size[1])
    f = float(focal_length_mm) * w / PIX3D_SENSOR_WIDTH_MM
    return np.array([[f, 0.0, w / 2.0], [0.0, f, h / 2.0], [0.0, 0.0, 1.0]])


def camera_from_pix3d(entry: Mapping[str, Any], crop: SquareCrop | None = None,
                      dtype: torch.dtype = torch.float32) -> Camera:
    """The camera of one ``pix3d.json`` entry (fields ``rot_mat``, ``trans_mat``, ``focal_length``,
    ``img_size`` = [w, h]) in the frame of this module, optionally after a square crop + resize."""
    R_p = np.asarray(entry["rot_mat"], dtype=np.float64).reshape(3, 3)
    t_p = np.asarray(entry["trans_mat"], dtype=np.float64).reshape(3)
    w, h = entry["img_size"]
    K = pix3d_intrinsics(entry["focal_length"], (w, h))
    cam = Camera.from_numpy(_PIX3D_TO_CV @ R_p, _PIX3D_TO_CV @ t_p, K, (int(h), int(w)), dtype=dtype)
    if crop is not None:
        cam = cam.crop_resize(crop.x0, crop.y0, crop.side, crop.out_size)
    return cam


def pix3d_extrinsics_from_cv(R_cv: np.ndarray, t_cv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The ``rot_mat``/``trans_mat`` that Pix3D would store for a camera given in this module's frame (used by
    the synthetic Pix3D writer, so that :func:`camera_from_pix3d` reads it back exactly)."""
    return _PIX3D_TO_CV @ np.asarray(R_cv), _PIX3D_TO_CV @ np.asarray(t_cv)
