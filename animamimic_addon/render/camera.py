"""Pinhole cameras (numpy): intrinsics, look-at, auto framing, orbits, Blender conversion.

Convention (records.Camera): OpenCV, x right, y down, z forward; pixel (col, row) covers
[col, col+1) x [row, row+1), so its centre is at (col + 0.5, row + 0.5) and the image
centre is at (width / 2, height / 2).  World space is Blender's (Z up, metres).

A Blender camera looks down its local -Z with +Y up; the OpenCV camera frame is that
frame rotated 180 degrees about X: ``cv_from_blender_cam = diag(1, -1, -1)``.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import InputError
from ..records import Camera

__all__ = ["intrinsics", "look_at", "frame_object", "orbit", "rotation_about", "from_blender", "to_blender",
           "project_np", "CV_FROM_BLENDER"]

CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0, 1.0])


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
    """Camera looking at the bbox centre from (azimuth, elevation), as close as keeps every vertex in view with ``margin``."""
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
    a = math.radians(degrees)
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    R = np.eye(3) + math.sin(a) * Kx + (1 - math.cos(a)) * Kx @ Kx
    c = np.asarray(center, np.float64).reshape(3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c
    return T


def orbit(cam: Camera, degrees: float, center, axis=(0.0, 0.0, 1.0)) -> Camera:
    """The camera moved rigidly by a rotation of ``degrees`` about ``axis`` through ``center`` (novel views)."""
    T = rotation_about(degrees, axis, center)
    return Camera(cam.K.copy(), cam.world_to_cam @ np.linalg.inv(T), cam.width, cam.height, cam.near, cam.far)


def project_np(points, cam: Camera):
    """Numpy projection: (N, 2) pixel coordinates and (N,) camera z of world points."""
    p = np.asarray(points, np.float64).reshape(-1, 3)
    c = p @ cam.world_to_cam[:3, :3].T + cam.world_to_cam[:3, 3]
    z = c[:, 2]
    uv = (c @ cam.K.T)[:, :2] / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
    return uv, z


def _fit_name(fit: str) -> str:
    f = str(fit).upper()
    if f not in ("AUTO", "HORIZONTAL", "VERTICAL"):
        raise InputError("sensor_fit", f"expected AUTO, HORIZONTAL or VERTICAL, got {fit!r}")
    return f


def from_blender(matrix_world, lens_mm: float, sensor_width: float, sensor_height: float, sensor_fit: str,
                 shift_x: float, shift_y: float, clip_start: float, clip_end: float, res_x: int, res_y: int,
                 pixel_aspect: float = 1.0) -> Camera:
    """Camera equal to a Blender perspective camera (res_* are final pixel counts, pixel_aspect = aspect_x / aspect_y)."""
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


def to_blender(cam: Camera, sensor_width: float = 36.0) -> dict:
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
