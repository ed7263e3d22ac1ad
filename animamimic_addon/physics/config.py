from dataclasses import dataclass


@dataclass
class Stage2Config:
    """Warp FEM soft-tissue refinement and material fitting."""

    enabled: bool = True
    edge_length_fac: float = 0.08  # pytetwild target edge length (fraction of bbox diagonal)
    youngs: float = 2e4  # initial Young's modulus (Pa)
    poisson: float = 0.4
    density: float = 1000.0
    substeps: int = 1
    newton_iters: int = 10
    newton_tol: float = 1e-4
    gravity: bool = False
    fit_iterations: int = 20
    fit_lr: float = 0.1  # Adam lr on log E
    levels: int = 2  # coarse-to-fine cluster subdivisions
    boundary_frac: float = 0.15  # share of tets nearest each joint that follow it
