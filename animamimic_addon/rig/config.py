from dataclasses import dataclass


@dataclass
class RigConfig:
    """Where the skeleton and weights come from, and the heuristic rigger's knobs."""

    source: str = "heuristic"  # heuristic | armature | file | unirig | rignet
    path: str = ""  # rig file (glTF/FBX/UniRig npz/RigNet txt) or learned rigger checkpoint
    voxel_pitch_frac: float = 1 / 150  # voxel pitch as a fraction of the bbox diagonal
    max_faces: int = 30000  # decimate larger meshes for skinning, then transfer weights
    max_influences: int = 4
    time_budget_s: float = 120.0
