"""Engine renderer: a sparse differentiable torch rasteriser (CPU and CUDA).

See render/raster.py for the method (contour-aware SoftRas silhouette, hard z-buffer
visibility, perspective-correct interpolation) and animamimic_addon/camera.py for the camera and its conventions.
"""
from .config import RenderConfig
from .raster import Fragments, face_adjacency, project, rasterize, render, render_preview, soft_radius, surface_points

__all__ = ["project", "render", "render_preview", "rasterize", "Fragments", "face_adjacency",
           "soft_radius", "surface_points", "RenderConfig"]
