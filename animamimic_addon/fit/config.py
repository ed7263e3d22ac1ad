from dataclasses import dataclass, field
from typing import ClassVar


@dataclass
class LossWeights:
    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "rgb": (0.0, 1e4), "mask": (0.0, 1e4), "track": (0.0, 1e4), "depth": (0.0, 1e4), "smooth1": (0.0, 1e4),
        "smooth2": (0.0, 1e4), "reg": (0.0, 1e4), "cover": (0.0, 1e4), "hinge": (0.0, 1e4),
    }

    rgb: float = 1.0
    mask: float = 0.3  # keyed masks a few % too large pull the fit at weight 1 (benchmarks/RESULTS.md, stage 1)
    track: float = 1.0
    depth: float = 0.3  # used only when a depth plug-in ran (a stronger weight was worse with true depth maps)
    smooth1: float = 0.1
    smooth2: float = 0.1
    reg: float = 0.1
    # mask pixels the render leaves empty pull the nearest projected vertex (fit/losses.py coverage_loss); off: no
    # better on average at default settings and slower (benchmarks/RESULTS.md, "Stage 1 options")
    cover: float = 0.0
    hinge: float = 0.0  # each non-root joint's rotation off its main axis over the clip (fit/losses.py off_axis_energy)


@dataclass
class Stage1Config:
    """Joint-motion fit (Adam on per-frame 6D rotations and translations)."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "iterations": (1, 100000), "lr": (1e-9, 10.0), "lr_decay": (0.0, 1.0), "batch_frames": (1, 10000),
        "theta_hat_deg": (0.0, 180.0), "pre_iterations": (0, 100000), "cover_margin_px": (0.0, 1000.0),
        "track_robust": (0.0, 10.0), "depth_anchor_free": (0.0, 10.0), "lateral_prior": (0.0, 1e4),
        "lateral_mirror_tol": (0.0, 1.0), "lateral_unique_tol": (0.0, 1.0), "lateral_min_view": (0.0, 1.0),
        "lateral_max_upright": (0.0, 1000.0), "depth_anchor": (0.0, 1e4), "track_occlusion_every": (0, 100000),
        "track_occlusion_tol": (0.0, 1.0), "warmup": (0, 100000), "trans_lr_scale": (0.0, 1000.0),
        "child_trans_scale": (0.0, 1000.0), "max_rejects": (1, 100000), "time_budget_s": (0.0, 1e7),
        "checkpoint_every": (0, 100000),
    }

    iterations: int = 300
    lr: float = 1e-2  # the paper uses 1e-3; too slow for 300 iterations (benchmarks/RESULTS.md)
    lr_decay: float = 0.1  # final lr = lr * lr_decay (cosine)
    batch_frames: int = 16  # frames per optimisation batch (bounded memory)
    theta_hat_deg: float = 90.0  # joint rotation clip for L_reg
    weights: LossWeights = field(default_factory=LossWeights)
    pre_iterations: int = 100  # cheap tracks-only iterations before the rendered ones (skipped without tracks)
    cover_margin_px: float = 1.0  # the coverage term ignores empty mask pixels this close to a projected vertex
    track_robust: float = 0.0  # Cauchy scale of the track loss, fraction of the image size (0 = plain distance)
    # move mask edges so frame 0 matches the rendered rest mesh (fit/losses.py); no gain with the depth anchor on
    mask_calibration: bool = False
    # mean: posed vertices' mean depth; rigid: rest centroid moved by the root only; auto: mean where the mesh has one
    # mirror plane (paired limbs), rigid where it has none (a bending column moves its mean depth; RESULTS.md)
    depth_anchor_mode: str = "auto"
    depth_anchor_free: float = 0.0  # no anchor penalty within this fraction of the diagonal of the rest depth
    # depth from one view: "auto" uses the no-sidestep prior (the centroid moves in the mesh's mirror plane) where
    # the mesh has exactly one upright mirror plane, is not an upright figure and the camera looks across the plane,
    # else the depth anchor
    depth_prior: str = "auto"  # auto | anchor | lateral | both
    lateral_prior: float = 3.0  # weight of the centroid's mean sideways drift (across the mirror plane) / diagonal
    lateral_parts: bool = True  # every joint's skin-weighted centroid moves in the plane, not only the whole mesh's
    lateral_mirror_tol: float = 0.02  # a mirror plane: the mirrored vertices lie this close (x diagonal) to the mesh
    lateral_unique_tol: float = 0.005  # ...and no upright plane 30+ degrees away mirrors it this well
    lateral_min_view: float = 0.35  # auto: only where |camera view direction . lateral axis| >= this (about 20 degrees off the front)
    lateral_max_upright: float = 1.5  # auto: not where height / front-to-back length > this (upright bipeds sway sideways)
    depth_anchor: float = 1.0  # weight of |mean camera depth - rest| / bbox diagonal (0 = off; see fit/losses.py)
    track_occlusion_every: int = 10  # re-derive track visibility from the fitted mesh's z-buffer every N iterations (0 = off)
    track_occlusion_tol: float = 0.01  # a track point is hidden when a surface is this much nearer (x bbox diagonal)
    warmup: int = 10  # iterations of linear lr warm-up
    trans_lr_scale: float = 1.0  # translation lr = lr * this * bbox diagonal
    child_trans_scale: float = 0.0  # extra factor on non-root translations (0 = fixed bone lengths)
    max_rejects: int = 20  # stop after this many non-finite steps
    time_budget_s: float = 0.0  # stop early after this many seconds (0 = no limit)
    checkpoint_every: int = 25  # with a cache folder: save the fit's state every N iterations (0 = off), resume there
