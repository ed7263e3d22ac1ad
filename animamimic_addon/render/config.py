from dataclasses import dataclass


@dataclass
class RenderConfig:
    """Differentiable rasteriser settings."""

    resolution: int = 256  # longest image side used for fitting
    sigma: float = 0.5  # soft-edge width in pixels^2 (SoftRas sigma): D = sigmoid(+-d^2 / sigma)
    gamma: float = 1e-4  # kept for config compatibility; visibility is a hard z-buffer (see render/raster.py)
    novel_view_deg: float = 45.0  # novel views at +- this angle about the vertical axis
    eps: float = 1e-4  # soft-edge cut-off: pairs with D < eps are dropped (radius sqrt(sigma ln(1/eps)) px)
    cull_backfaces: bool = True  # draw front faces only (closed meshes); False = two-sided
    ambient: float = 0.35  # Lambert shading: ambient term
    diffuse: float = 0.65  # Lambert shading: headlight intensity (two-sided |n . l|)
    max_pairs: int = 4_000_000  # (pixel, face) candidate pairs per chunk, bounds the no-grad memory
