"""The pinhole camera: one type (:class:`Camera`) with its image rescaling, projection (numpy and torch),
orbits and Blender conversion, plus the constructors (intrinsics, look-at, auto framing).

Convention: OpenCV, x right, y down, z forward; pixel (col, row) covers [col, col+1) x [row, row+1), so its
centre is at (col + 0.5, row + 0.5) and the image centre is at (width / 2, height / 2).  World space is
Blender's (Z up, metres).  Images are indexed ``[row, col]`` = ``[y, x]``.

A Blender camera looks down its local -Z with +Y up; the OpenCV camera frame is that frame rotated
180 degrees about X: ``cv_from_blender_cam = diag(1, -1, -1)``.  The bpy side (reading and writing camera
objects) is ops/bridge.py; it calls :meth:`Camera.from_blender` and :meth:`Camera.to_blender`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .errors import InputError

__all__ = ["Camera", "intrinsics", "look_at", "view_direction", "frame_object", "rotation_about", "orbit_matrix",
           "project", "pinhole", "CV_FROM_BLENDER"]

CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])


def _is_torch(a) -> bool:
    return type(a).__module__.split(".")[0] == "torch"


def pinhole(c, K, eps: float = 1e-12):
    """Camera-space points c (..., 3) -> pixel xy (..., 2) and camera z (...); K broadcastable to (..., 3, 3).

    numpy or torch (differentiable); |z| <= eps is replaced by eps before the division.
    """
    z = c[..., 2]
    if _is_torch(c):
        import torch

        zs = torch.where(z.abs() > eps, z, torch.full_like(z, eps))
        stack = torch.stack
    else:
        zs = np.where(np.abs(z) > eps, z, eps)
        stack = np.stack
    X, Y = c[..., 0] / zs, c[..., 1] / zs
    x = K[..., 0, 0] * X + K[..., 0, 1] * Y + K[..., 0, 2]
    y = K[..., 1, 1] * Y + K[..., 1, 2]
    return stack([x, y], -1), z


def project(points, K, world_to_cam, eps: float = 1e-12):
    """World points (..., 3) -> pixel xy (..., 2) and camera z (...) for intrinsics K and a (4, 4) world_to_cam.

    A torch tensor in gives differentiable tensors out (its dtype and device; K and world_to_cam may be
    tensors or arrays); anything else is projected in float64 numpy.
    """
    if _is_torch(points):
        import torch

        K = torch.as_tensor(K, dtype=points.dtype, device=points.device)
        M = torch.as_tensor(world_to_cam, dtype=points.dtype, device=points.device)
    else:
        points = np.asarray(points, np.float64)
        K, M = np.asarray(K, np.float64), np.asarray(world_to_cam, np.float64)
    return pinhole(points @ M[:3, :3].T + M[:3, 3], K, eps)


@dataclass
class Camera:
    """Pinhole camera, OpenCV convention: x right, y down, z forward."""

    K: np.ndarray  # (3, 3) intrinsics in pixels
    world_to_cam: np.ndarray  # (4, 4)
    width: int
    height: int
    near: float = 0.01
    far: float = 1000.0

    def __post_init__(self):
        self.K = np.asarray(self.K, np.float64).reshape(3, 3)
        self.world_to_cam = np.asarray(self.world_to_cam, np.float64).reshape(4, 4)
        self.width, self.height = int(self.width), int(self.height)

    @property
    def position(self) -> np.ndarray:
        return np.linalg.inv(self.world_to_cam)[:3, 3]

    def scaled(self, size) -> "Camera":
        """The same camera (pose, field of view) at another image size: ``size`` is (width, height), or the longest
        side in pixels (the other side rounded, at least 8)."""
        if isinstance(size, (tuple, list)):
            w, h = int(size[0]), int(size[1])
        else:
            s = float(size) / max(self.width, self.height)
            w, h = max(8, int(round(self.width * s))), max(8, int(round(self.height * s)))
        K = self.K.copy()
        K[0] *= w / self.width
        K[1] *= h / self.height
        return Camera(K, self.world_to_cam.copy(), w, h, self.near, self.far)

    def at_most(self, max_side: int) -> "Camera":
        """Shrunk (:meth:`scaled`) so its longest side is at most ``max_side``; itself when it already is (or
        ``max_side`` <= 0)."""
        if max_side <= 0 or max_side >= max(self.width, self.height):
            return self
        return self.scaled(int(max_side))

    def project(self, points, eps: float = 1e-12):
        """Pixel xy (..., 2) and camera z (...) of world points (..., 3): numpy (float64) or torch (differentiable)."""
        return project(points, self.K, self.world_to_cam, eps)

    def orbit(self, degrees: float, center, axis=(0.0, 0.0, 1.0)) -> "Camera":
        """The camera moved rigidly by a rotation of ``degrees`` about ``axis`` through ``center`` (novel views)."""
        return Camera(self.K.copy(), orbit_matrix(self.world_to_cam, degrees, center, axis), self.width, self.height,
                      self.near, self.far)

    @staticmethod
    def from_blender(matrix_world, lens_mm: float, sensor_width: float, sensor_height: float, sensor_fit: str,
                     shift_x: float, shift_y: float, clip_start: float, clip_end: float, res_x: int, res_y: int,
                     pixel_aspect: float = 1.0) -> "Camera":
        """Camera equal to a Blender perspective camera (res_* are final pixel counts, pixel_aspect = aspect_x /
        aspect_y)."""
        return _from_blender(matrix_world, lens_mm, sensor_width, sensor_height, sensor_fit, shift_x, shift_y,
                             clip_start, clip_end, res_x, res_y, pixel_aspect)

    def to_blender(self, sensor_width: float = 36.0) -> dict:
        """Blender camera parameters (HORIZONTAL fit) reproducing this camera: keys as from_blender's arguments."""
        return _to_blender(self, sensor_width)

    def to_dict(self) -> dict:
        return {"K": self.K.tolist(), "world_to_cam": self.world_to_cam.tolist(), "width": self.width,
                "height": self.height, "near": self.near, "far": self.far}

    @staticmethod
    def from_dict(d: dict) -> "Camera":
        return Camera(np.array(d["K"]), np.array(d["world_to_cam"]), d["width"], d["height"],
                      d.get("near", 0.01), d.get("far", 1000.0))


def intrinsics(width: int, height: int, fov_deg: float, sensor_fit: str = "auto") -> np.ndarray:
    """(3, 3) K for a field of view along the larger side ("auto"), "horizontal" or "vertical"."""
    if not (0.0 < float(fov_deg) < 180.0):
        raise InputError("fov_deg", f"must be in (0, 180), got {fov_deg}")
    fit = sensor_fit.lower()
    if fit == "auto":
        fit = "horizontal" if width >= height else "vertical"
    if fit not in ("horizontal", "vertical"):
        raise InputError("sensor_fit", f"expected auto, horizontal or vertical, got {sensor_fit!r}")
    side = width if fit == "horizontal" else height
    f = 0.5 * side / math.tan(math.radians(fov_deg) / 2.0)
    return np.array([[f, 0.0, width / 2.0], [0.0, f, height / 2.0], [0.0, 0.0, 1.0]])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world_to_cam of an OpenCV camera at ``eye`` looking at ``target`` with ``up`` up."""
    eye, target, up = (np.asarray(a, np.float64).reshape(3) for a in (eye, target, up))
    z = target - eye
    n = np.linalg.norm(z)
    if not np.isfinite(n) or n < 1e-12:
        raise InputError("look_at", "eye and target coincide")
    z /= n
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9 * max(1.0, np.linalg.norm(up)):  # up parallel to the view direction
        alt = np.array([0.0, 1.0, 0.0]) if abs(z[1]) < 0.9 else np.array([1.0, 0.0, 0.0])
        x = np.cross(z, alt)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    M = np.eye(4)
    M[:3, :3] = np.stack([x, y, z])
    M[:3, 3] = -M[:3, :3] @ eye
    return M


def view_direction(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Unit vector from the object towards the eye; azimuth 0 = front (-Y), positive = counter-clockwise about Z."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    return np.array([math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), math.sin(e)])


def frame_object(vertices, width: int, height: int, fov_deg: float = 40.0, azimuth_deg: float = 0.0,
                 elevation_deg: float = 10.0, margin: float = 1.15) -> Camera:
    """Camera looking at the bbox centre from (azimuth, elevation), as close as keeps every vertex in view with
    ``margin``."""
    v = np.asarray(vertices, np.float64).reshape(-1, 3)
    v = v[np.isfinite(v).all(1)]
    if v.shape[0] == 0:
        raise InputError("vertices", "no finite vertices to frame")
    if width < 1 or height < 1:
        raise InputError("resolution", f"must be positive, got {width}x{height}")
    margin = max(float(margin), 1.0)
    center = 0.5 * (v.min(0) + v.max(0))
    radius = max(float(np.linalg.norm(v - center, axis=1).max()), 1e-6)
    K = intrinsics(width, height, fov_deg)
    d = view_direction(azimuth_deg, elevation_deg)
    R = look_at(center + d, center)[:3, :3]
    rel = (v - center) @ R.T  # camera-oriented coordinates relative to the centre (camera at z = -D)
    tan_x = (width / 2.0) / K[0, 0]
    tan_y = (height / 2.0) / K[1, 1]
    D = max(float(np.max(np.abs(rel[:, 0]) * margin / tan_x - rel[:, 2])),
            float(np.max(np.abs(rel[:, 1]) * margin / tan_y - rel[:, 2])),
            float(np.max(-rel[:, 2])) + 0.05 * radius)
    eye = center + D * d
    M = look_at(eye, center)
    z = rel[:, 2] + D
    near = max(1e-4, 0.5 * float(z.min()))
    far = max(near * 10.0, 2.0 * float(z.max()) + radius)
    return Camera(K, M, width, height, near=near, far=far)


def rotation_about(degrees: float, axis=(0.0, 0.0, 1.0), center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """(4, 4) rigid rotation by ``degrees`` (right-handed) about ``axis`` through ``center``."""
    k = np.asarray(axis, np.float64).reshape(3)
    n = np.linalg.norm(k)
    if n < 1e-12:
        raise InputError("axis", "must be non-zero")
    k = k / n
    import torch

    from .kinematics import axis_angle_to_matrix

    R = axis_angle_to_matrix(torch.from_numpy(k * math.radians(degrees))).numpy()
    c = np.asarray(center, np.float64).reshape(3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c
    return T


def orbit_matrix(world_to_cam, degrees: float, center, axis=(0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) world_to_cam of a camera moved rigidly by ``degrees`` about ``axis`` through ``center``."""
    return np.asarray(world_to_cam, np.float64) @ np.linalg.inv(rotation_about(degrees, axis, center))


def _fit_name(fit: str) -> str:
    f = str(fit).upper()
    if f not in ("AUTO", "HORIZONTAL", "VERTICAL"):
        raise InputError("sensor_fit", f"expected AUTO, HORIZONTAL or VERTICAL, got {fit!r}")
    return f


def _from_blender(matrix_world, lens_mm: float, sensor_width: float, sensor_height: float, sensor_fit: str,
                 shift_x: float, shift_y: float, clip_start: float, clip_end: float, res_x: int, res_y: int,
                 pixel_aspect: float = 1.0) -> Camera:
    """Camera equal to a Blender perspective camera (res_* are final pixel counts, pixel_aspect = aspect_x /
    aspect_y)."""
    fit = _fit_name(sensor_fit)
    res_x, res_y = int(res_x), int(res_y)
    if res_x < 1 or res_y < 1 or lens_mm <= 0 or sensor_width <= 0 or sensor_height <= 0 or pixel_aspect <= 0:
        raise InputError("camera", "resolution, lens, sensor size and pixel aspect must be positive")
    ycor = 1.0 / float(pixel_aspect)  # Blender's aspect_y / aspect_x
    sensor = sensor_height if fit == "VERTICAL" else sensor_width
    if fit == "AUTO":
        fit = "HORIZONTAL" if pixel_aspect * res_x >= res_y else "VERTICAL"
    viewfac = res_x if fit == "HORIZONTAL" else ycor * res_y
    fx = lens_mm * viewfac / sensor
    fy = fx / ycor
    cx = res_x / 2.0 - shift_x * viewfac
    cy = res_y / 2.0 + shift_y * viewfac / ycor
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    Mw = np.array(matrix_world, np.float64).reshape(4, 4)
    R = Mw[:3, :3]
    scale = np.linalg.norm(R, axis=0)
    if (scale < 1e-12).any():
        raise InputError("camera matrix_world", "has a zero scale")
    Mn = np.eye(4)
    Mn[:3, :3] = R / scale
    Mn[:3, 3] = Mw[:3, 3]
    world_to_cam = CV_FROM_BLENDER @ np.linalg.inv(Mn)
    return Camera(K, world_to_cam, res_x, res_y, near=float(clip_start), far=float(clip_end))


def _to_blender(cam: Camera, sensor_width: float = 36.0) -> dict:
    """Blender camera parameters (HORIZONTAL fit) reproducing ``cam``: keys as from_blender's arguments."""
    K = cam.K
    W, H = cam.width, cam.height
    fx, fy = float(K[0, 0]), float(K[1, 1])
    pixel_aspect = fy / fx
    ycor = 1.0 / pixel_aspect
    viewfac = float(W)
    mw = np.linalg.inv(cam.world_to_cam) @ CV_FROM_BLENDER
    return {
        "matrix_world": mw.tolist(),
        "lens_mm": fx * sensor_width / viewfac,
        "sensor_width": float(sensor_width),
        "sensor_height": float(sensor_width) * H / W,
        "sensor_fit": "HORIZONTAL",
        "shift_x": (W / 2.0 - float(K[0, 2])) / viewfac,
        "shift_y": (float(K[1, 2]) - H / 2.0) * ycor / viewfac,
        "clip_start": float(cam.near),
        "clip_end": float(cam.far),
        "res_x": int(W),
        "res_y": int(H),
        "pixel_aspect": pixel_aspect,
    }
