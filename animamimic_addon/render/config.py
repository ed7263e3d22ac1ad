from dataclasses import dataclass
from typing import ClassVar


@dataclass
class RenderConfig:
    """Differentiable rasteriser settings."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "resolution": (16, 8192), "sigma": (1e-6, 1000.0), "gamma": (0.0, 1.0), "novel_view_deg": (0.0, 180.0),
        "eps": (1e-12, 0.5), "ambient": (0.0, 1.0), "diffuse": (0.0, 1.0), "max_pairs": (1024, 1 << 34),
    }

    resolution: int = 256  # longest image side used for fitting
    sigma: float = 0.5  # soft-edge width in pixels^2 (SoftRas sigma): D = sigmoid(+-d^2 / sigma)
    gamma: float = 1e-4  # kept for config compatibility; visibility is a hard z-buffer (see render/raster.py)
    novel_view_deg: float = 45.0  # novel views at +- this angle about the vertical axis
    eps: float = 1e-4  # soft-edge cut-off: pairs with D < eps are dropped (radius sqrt(sigma ln(1/eps)) px)
    cull_backfaces: bool = True  # draw front faces only (closed meshes); False = two-sided
    ambient: float = 0.35  # Lambert shading: ambient term
    diffuse: float = 0.65  # Lambert shading: headlight intensity (two-sided |n . l|)
    max_pairs: int = 4_000_000  # (pixel, face) candidate pairs per chunk, bounds the no-grad memory
