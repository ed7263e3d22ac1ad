from dataclasses import dataclass


@dataclass
class RenderConfig:
    """Differentiable rasteriser settings."""

    resolution: int = 256  # longest image side used for fitting
    sigma: float = 0.5  # soft-edge width in pixels^2 (SoftRas sigma)
    gamma: float = 1e-4  # depth softmax temperature
    novel_view_deg: float = 45.0  # novel views at +- this angle about the vertical axis
