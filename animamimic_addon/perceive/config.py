from dataclasses import dataclass


@dataclass
class PerceiveConfig:
    """Masks, tracks and depth extracted from the reference frames."""

    mask: str = "key"  # key (background keying + GrabCut) | sam2
    tracks: str = "lk"  # lk (pyramidal Lucas-Kanade, fwd-bwd check) | flow | cotracker3
    n_tracks: int = 600
    depth: str = "none"  # none | depth_anything_v2 | vggt
    weights_dir: str = ""  # local folder of learned plug-in checkpoints (never downloaded)
    misalign_warn_px: float = 4.0
