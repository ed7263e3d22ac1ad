from dataclasses import dataclass
from typing import ClassVar


@dataclass
class RigConfig:
    """Where the skeleton and weights come from, and the heuristic rigger's knobs."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "voxel_pitch_frac": (1e-5, 0.5), "max_faces": (4, 100000000), "max_influences": (1, 16),
        "time_budget_s": (0.0, 1e7), "max_voxels": (1000, 1 << 34), "max_inside_voxels": (100, 1 << 34),
        "ball_scale": (0.0, 100.0), "ball_const": (0.0, 100.0), "prune_factor": (0.0, 100.0),
        "min_chain_frac": (0.0, 1.0), "merge_factor": (0.0, 100.0), "rdp_factor": (0.0, 100.0),
        "split_factor": (0.0, 1000.0), "min_bone_frac": (0.0, 1.0), "max_joints": (2, 1000),
        "socket_factor": (0.0, 100.0), "min_weight": (0.0, 0.5), "rigid_piece_frac": (0.0, 1.0),
    }

    source: str = "heuristic"  # heuristic | armature | file | unirig | rignet
    path: str = ""  # rig file (glTF/FBX/UniRig npz/RigNet txt) or learned rigger checkpoint
    voxel_pitch_frac: float = 1 / 150  # voxel pitch as a fraction of the bbox diagonal
    max_faces: int = 30000  # decimate larger meshes for skinning, then transfer weights
    max_influences: int = 4
    time_budget_s: float = 120.0
    # heuristic rigger (rigging.md §1.3, §2)
    max_voxels: int = 3_000_000  # the pitch grows until the grid fits
    max_inside_voxels: int = 200_000  # ... and until the volume has at most this many voxels
    ball_scale: float = 2.5  # TEASAR: cover a ball of ball_scale x radius + ball_const voxels per path voxel
    ball_const: float = 2.0
    prune_factor: float = 2.0  # drop leaf chains shorter than this x the junction radius
    min_chain_frac: float = 0.04  # ... or shorter than this fraction of the bbox diagonal
    merge_factor: float = 1.5  # merge branch nodes closer than this x their radius into one junction
    rdp_factor: float = 0.6  # bend tolerance (RDP) in median chain radii
    split_factor: float = 6.0  # split bones longer than this many local radii
    min_bone_frac: float = 0.05  # ... but never shorter than this fraction of the diagonal
    max_joints: int = 100  # bones get longer (fewer joints) until the tree has at most this many
    socket_factor: float = 1.0  # socket joint this many junction radii down each limb
    min_weight: float = 0.025  # weights below this are dropped (Blender's threshold)
    rigid_piece_frac: float = 0.1  # loose pieces smaller than this x diagonal move rigidly
    visibility: bool = True  # bone heat: only bones a vertex can see heat it
    unirig_python: str = ""  # python of the UniRig environment ("" = this interpreter)
