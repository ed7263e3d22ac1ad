from dataclasses import dataclass
from typing import ClassVar


@dataclass
class PerceiveConfig:
    """Masks, tracks and depth extracted from the reference frames."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "n_tracks": (0, 100000), "misalign_warn_px": (0.0, 1e4), "aspect_tol": (0.0, 1.0),
        "key_threshold": (0.0, 1000.0), "key_softness": (0.0, 1000.0), "shadow_weight": (0.0, 1.0),
        "grabcut_iters": (0, 100), "grabcut_band_px": (0, 1000), "mask_window": (0, 100), "matte_window": (1, 1001),
        "min_component_frac": (0.0, 1.0), "track_fb_px": (0.0, 1000.0), "lk_window": (3, 255), "lk_levels": (0, 10),
        "track_mask_margin_px": (0, 1000), "seed": (0, 2**63 - 1), "max_frames": (1, 1000000),
        "max_frame_pixels": (1, 1 << 34),
    }

    mask: str = "key"  # key (background keying + GrabCut) | sam2
    # flow (chained DIS dense flow) | lk (pyramidal Lucas-Kanade), both forward-backward checked;
    # cotracker3 | alltracker (learned plug-ins, local weights)
    tracks: str = "flow"
    n_tracks: int = 600
    depth: str = "none"  # none | depth_anything_v2 | vggt
    weights_dir: str = ""  # local folder of learned plug-in checkpoints (never downloaded)
    misalign_warn_px: float = 4.0
    # -- frames ------------------------------------------------------------------------------
    # caps checked from the files' headers before anything is decoded (io/frames.py); raise them to load more
    max_frames: int = 1000  # frames of one clip (after --fps resampling)
    max_frame_pixels: int = 40_000_000  # width x height of one decoded frame (8K UHD is 33 M)
    aspect: str = "auto"  # auto | letterbox | crop | stretch: how frames unlike the camera's aspect are fitted
    aspect_tol: float = 0.01  # relative aspect-ratio difference tolerated silently
    background: str = "auto"  # auto (frame border median) | canonical (the render's background colour)
    # -- keying masks ------------------------------------------------------------------------
    key_threshold: float = 14.0  # CIE Lab distance to the background colour at which alpha is 0.5
    key_softness: float = 6.0  # Lab distance over which the key alpha ramps from 0 to 1
    shadow_weight: float = 1.0  # < 1 discounts darkening of the background (cast shadows) in the key
    grabcut_iters: int = 3  # 0 disables GrabCut refinement
    grabcut_band_px: int = 6  # width of the "probable background" ring outside the keyed mask
    mask_temporal: str = "flow"  # flow (neighbours warped by DIS flow) | median | none
    mask_window: int = 1  # temporal half-window in frames
    matte: bool = True  # soft alpha on the mask edge from the compositing equation (else a blurred edge)
    matte_window: int = 25  # window (px) of sure-foreground pixels whose mean colour is the edge's foreground
    min_component_frac: float = 0.02  # drop blobs smaller than this fraction of the largest
    sam2_checkpoint: str = ""  # sam2.1_hiera_*.pt (absolute, or relative to weights_dir)
    sam2_config: str = "configs/sam2.1/sam2.1_hiera_t.yaml"
    # -- tracks ------------------------------------------------------------------------------
    track_fb_px: float = 2.0  # forward-backward error above which a point is lost in that frame
    lk_window: int = 15  # Lucas-Kanade window side (pixels)
    lk_levels: int = 3  # pyramid levels
    track_anchor: bool = True  # refine each chained position against frame 0 (limits drift)
    track_anchor_check: bool = True  # keep a refinement only where it matches frame 0's patch better
    track_reacquire: bool = True  # lost points may be re-found from frame 0 near their neighbours' motion
    track_mask_margin_px: int = 3  # a tracked point must lie within the mask dilated by this
    flow_preset: str = "medium"  # DIS preset for tracks="flow": ultrafast | fast | medium
    cotracker_checkpoint: str = ""  # scaled_offline.pth
    alltracker_checkpoint: str = ""  # alltracker.pth
    alltracker_code: str = ""  # local clone of aharley/alltracker (not pip-installable)
    # -- depth -------------------------------------------------------------------------------
    depth_checkpoint: str = ""  # depth_anything_v2_vits.pth or the VGGT model.pt
    seed: int = 0  # query-point sampling jitter
