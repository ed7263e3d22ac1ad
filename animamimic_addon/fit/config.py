from dataclasses import dataclass, field


@dataclass
class LossWeights:
    rgb: float = 1.0
    mask: float = 1.0
    track: float = 1.0
    depth: float = 0.0
    smooth1: float = 0.1
    smooth2: float = 0.1
    reg: float = 0.1


@dataclass
class Stage1Config:
    """Joint-motion fit (Adam on per-frame 6D rotations and translations)."""

    iterations: int = 300
    lr: float = 1e-3
    lr_decay: float = 0.1  # final lr = lr * lr_decay (cosine)
    batch_frames: int = 16  # frames per optimisation batch (bounded memory)
    theta_hat_deg: float = 90.0  # joint rotation clip for L_reg
    weights: LossWeights = field(default_factory=LossWeights)
