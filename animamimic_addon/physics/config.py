from dataclasses import dataclass
from typing import ClassVar


@dataclass
class Stage2Config:
    """Warp FEM soft-tissue refinement and material fitting."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "edge_length_fac": (1e-4, 0.99), "envelope": (1e-6, 0.099), "youngs": (1.0, 1e12), "poisson": (0.0, 0.49),
        "density": (1e-3, 1e6), "substeps": (1, 1000), "newton_iters": (1, 1000), "newton_tol": (1e-12, 1.0),
        "fit_iterations": (0, 10000), "fit_lr": (0.0, 100.0), "global_search": (0, 1000),
        "fit_patience": (0, 10000), "fit_min_gain": (0.0, 1.0),
        "global_search_factor": (1.0, 1000.0), "levels": (1, 20), "boundary_frac": (0.0, 1.0),
        "boundary_min_weight": (0.0, 1.0), "cg_tol": (1e-15, 1.0), "cg_max_iter": (1, 100000),
        "cg_forcing": (0.0, 0.99), "adjoint_tol": (1e-15, 1.0), "line_search_max": (0, 100),
        "youngs_min": (0.001, 1e12), "youngs_max": (0.001, 1e12),
        "max_faces": (4, 10000000), "min_cluster_tets": (1, 10000000), "reference_size": (0.0, 1e6),
        "keep_loss_tolerance": (0.0, 10.0), "keep_loss_gain": (0.0, 1.0), "keep_iou_drop": (-1.0, 1.0),
        "silhouette_margin_px": (0.0, 1000.0), "shading_tolerance": (0.0, 100.0), "keep_check_every": (1, 10000),
        "time_budget_s": (0.0, 1e7),
    }

    enabled: bool = True
    edge_length_fac: float = 0.08  # pytetwild target edge length (fraction of bbox diagonal)
    # fTetWild epsilon: how far the tet boundary may stray from the surface (fraction of bbox diagonal)
    envelope: float = 2e-3
    youngs: float = 2e4  # initial Young's modulus (Pa)
    poisson: float = 0.4
    density: float = 1000.0
    substeps: int = 1
    newton_iters: int = 20  # per step; converged steps stop early
    # relative residual |grad|_inf / (mean mass * edge / h^2); 1e-4 gives the same loss to 5 digits, 11 % slower
    newton_tol: float = 1e-3
    gravity: bool = False
    # Adam on log E, per level: at lr 0.1 the loss fell by the same step each iteration for 40 iterations (step-
    # bound); at 0.5, 5 a level reach as low a loss with 15 forward simulations instead of 45 (Fox, Horse; RESULTS.md)
    fit_iterations: int = 5
    fit_lr: float = 0.5
    # a level stops when its best loss of the last fit_patience iterations is not fit_min_gain (relative) below the
    # best before them (0 = run every iteration): the material fit moves the loss by tenths of a percent
    fit_patience: int = 3
    fit_min_gain: float = 1e-3
    # ... and stops at once when fit_patience steps at its gradient's first-order rate could not gain that much
    fit_gradient_stop: bool = True
    global_search: int = 5  # forward simulations of a 1-D search for one common E before the per-cluster fit (0 = off)
    global_search_factor: float = 4.0  # that search steps E by this factor
    levels: int = 2  # coarse-to-fine levels: 1 = one cluster per bone, each further level halves clusters
    boundary_frac: float = 0.15  # share of tets nearest each joint that follow it
    # a tet vertex follows a joint only if that joint holds this much of its skin weight
    boundary_min_weight: float = 0.9
    cg_tol: float = 1e-6  # relative PCG residual of each Newton linear solve
    cg_max_iter: int = 400
    # inexact Newton: each Newton step's PCG stops at the Eisenstat-Walker forcing term, at most this (0 = at cg_tol)
    cg_forcing: float = 0.1
    # relative PCG residual of the adjoint solves: 1e-3 takes 36 % fewer PCG iterations than 1e-6 at a loss per Adam
    # iteration within 2e-5 (relative) of it (Horse, quick preset, stage2_fit.py)
    adjoint_tol: float = 1e-3
    # each simulation of the fit starts its Newton solves from the previous simulation's state at the same frame
    warm_start: bool = True
    cg_cuda_graph: bool = True  # on CUDA, PCG iterations replay as CUDA graphs (no host sync per iteration)
    line_search_max: int = 12
    youngs_min: float = 1e2  # log E is clamped to [log youngs_min, log youngs_max]
    youngs_max: float = 1e8
    max_faces: int = 20000  # surfaces above this are decimated before tetrahedralisation
    min_cluster_tets: int = 8  # clusters smaller than 2x this are not split further
    reference_size: float = 1.5  # simulate as if the tet mesh's bbox diagonal were this many metres (0 = as is)
    # 'delta': skinned surface + simulated displacement from the skinned tets; 'embedded': embedded tets
    surface: str = "delta"
    keep_loss_tolerance: float = 0.05  # 'improved' when artifacts drop and the loss rises at most this fraction,
    keep_loss_gain: float = 0.05  # or when the loss falls by at least this fraction (motion skinning cannot show)
    # and never when its silhouette IoU with the reference masks is below skinning's by more than this
    # (rounding; < 0: no check)
    keep_iou_drop: float = 1e-4
    # the physics displacement never changes the input view's rendered silhouette (scaled, then reverted)
    silhouette_hold: bool = True
    silhouette_margin_px: float = 1.0  # (render pixels) how far short of the contour a held vertex stops
    shading_hold: bool = True  # ... nor makes a frame's colour error against the video grow (rgb term on)
    shading_tolerance: float = 0.0  # (relative) growth of a frame's summed squared colour error allowed
    # the hold scales only the displacement across the camera rays; along them nothing moves in the image
    hold_keeps_depth: bool = True
    # remove the physics displacement where it makes self-intersections skinning does not have
    crossing_guard: bool = True
    keep_check_every: int = 4  # self-intersections for that decision are counted on every N-th frame
    # no simulation starts that would end past this many seconds, judged by the last one (0 = no limit);
    # the best so far is kept
    time_budget_s: float = 900.0
