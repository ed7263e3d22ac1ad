"""Engine renderer: cameras (numpy) and a sparse differentiable torch rasteriser (CPU and CUDA).

See render/raster.py for the method (contour-aware SoftRas silhouette, hard z-buffer
visibility, perspective-correct interpolation) and render/camera.py for conventions.
"""
from .camera import frame_object, from_blender, intrinsics, look_at, orbit, project_np, rotation_about, to_blender
from .config import RenderConfig
from .raster import (Fragments, face_adjacency, project, rasterize, render, render_preview, soft_radius,
                     surface_points)

__all__ = ["intrinsics", "look_at", "frame_object", "orbit", "rotation_about", "from_blender", "to_blender",
           "project", "project_np", "render", "render_preview", "rasterize", "Fragments", "face_adjacency",
           "soft_radius", "surface_points", "RenderConfig"]
