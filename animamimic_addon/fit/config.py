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
class ArticulationConfig:
    """Joint degrees of freedom and limits from the rig's geometry (rig/articulation.py, fit/params.py).

    Leg joints (off the mirror plane, pointing down) bend about the body's left-right axis: the first
    ``upper_joints`` of a leg with bounded abduction and twist, the others as hinges; body joints (spine, neck,
    tail, head) bend a bounded angle per segment.  Angles are ``limit * tanh(u / limit)`` of free parameters u
    (a reparametrisation, not a penalty); an off-axis limit of 0 removes that axis.
    """

    RANGES: ClassVar[dict] = {"flex_deg": (0.0, 180.0), "upper_abduction_deg": (0.0, 180.0),
                              "upper_twist_deg": (0.0, 180.0), "hinge_off_axis_deg": (0.0, 180.0),
                              "body_bend_deg": (0.0, 180.0), "body_twist_deg": (0.0, 180.0), "upper_joints": (0, 8),
                              "off_plane": (0.0, 1.0), "foot_tol": (0.0, 0.5), "lr_scale": (0.0, 100.0)}

    enabled: bool = True
    flex_deg: float = 150.0  # flexion about the hinge axis (legs)
    upper_abduction_deg: float = 20.0  # the upper leg joint's rotation out of the leg's plane
    upper_twist_deg: float = 10.0  # ...and about its bone
    hinge_off_axis_deg: float = 0.0  # distal leg joints off their hinge axis (0 = pure hinge)
    body_bend_deg: float = 45.0  # spine/neck/tail/head bend per segment, about each axis across the bone
    body_twist_deg: float = 15.0  # ...and about the bone
    upper_joints: int = 1  # joints at the top of a leg that are not hinges
    off_plane: float = 0.02  # a chain is off the mirror plane when its mean offset from it > this x diagonal
    foot_tol: float = 0.02  # a leg's lowest vertex this close (x diagonal) to the rest ground is a foot
    lr_scale: float = 2.0  # the bounded angles' lr = stage1.lr x this



@dataclass
class GroundConfig:
    """Ground plane and foot contact (fit/losses.py ``GroundContact``): the plane under the rest pose along +Z.

    Feet (rig/articulation.py) do not go below it (``floor``); a foot in stance (within ``contact_height`` of the
    plane and moving less than ``contact_speed`` per frame, from the current fit) does not slide and lies where its
    pixel ray meets the plane (``stance``).  Off where the rig has no feet on the rest ground, and off by default.
    """

    RANGES: ClassVar[dict] = {"floor": (0.0, 1e4), "stance": (0.0, 1e4), "contact_height": (0.0, 0.5),
                              "contact_speed": (0.0, 0.5), "min_grazing_deg": (0.0, 45.0)}

    # off by default: on the Fox Run (CPU, --quick) it raised the vertex error 3.12 -> 4.51 % and cut the input IoU
    # 0.885 -> 0.842 (benchmarks/results/bench_cpu_quick_priors_ablation_fox.json, variants no_ground vs stage1)
    enabled: bool = False
    floor: float = 10.0  # weight of the feet's mean depth below the plane / diagonal
    stance: float = 1.0  # weight of stance feet's slide plus their distance to their ray's point on the plane
    contact_height: float = 0.02  # x diagonal
    contact_speed: float = 0.01  # x diagonal per frame
    min_grazing_deg: float = 3.0  # no ray term where the pixel ray meets the plane flatter than this



@dataclass
class BodyInitConfig:
    """Whole-body motion initialisation (fit/body_init.py): before the fit, the root follows the frames' 2D motion.

    Per frame, the best 2D similarity (rotation, scale, shift) taking the rest pose's projected track points to the
    frame's visible tracks, or where too few are visible the mask's moments against the rendered rest mesh's (the
    principal axis, unless the silhouette is near round: axis ratio below ``min_axis_ratio``), becomes a root motion:
    the rotation about the viewing ray through the body's centroid, the shift and the scale (depth, pinhole) a
    translation.  Then ``iterations`` root-only iterations of the mask + track loss refine it.  It runs only where the
    estimate turns the body at least ``min_turn_deg`` (a rear, a turn) or a turn out of the image plane (a roll, a
    pitch or a yaw of the whole body, ``orientations``) lowers the data energy, and the result starts the fit only
    where its energy is lower than the rest pose's.  Off where the caller gives an initial motion.
    """

    RANGES: ClassVar[dict] = {"iterations": (0, 10000), "min_tracks": (3, 100000), "min_axis_ratio": (1.0, 100.0),
                              "min_area": (0.0, 1.0), "max_scale": (1.0, 10.0), "min_turn_deg": (0.0, 180.0),
                              "orientation_switch": (0.0, 100.0), "min_orientation_gain": (0.0, 1.0)}

    enabled: bool = True
    iterations: int = 30  # root-only iterations of the rendered mask + track loss (0 = the 2D estimate alone)
    min_tracks: int = 8  # visible tracks a frame needs for its similarity from tracks (else the mask's moments)
    min_axis_ratio: float = 1.3  # principal axes this unequal (sqrt of the eigenvalue ratio) give a mask rotation
    min_area: float = 0.1  # a mask smaller than this x the rest silhouette's area keeps its neighbour's estimate
    max_scale: float = 2.0  # the 2D scale change (depth change) is clipped to [1 / this, this]
    # runs only where the 2D estimate turns the body this far (degrees, its most-turned quarter of frames): a rear, a
    # fall or a turn, not a walk, a gallop or a slither, whose limbs and bending turn the estimate up to ~18 degrees
    min_turn_deg: float = 30.0
    # out-of-image turns (fit/body_init.py orientation_search): the whole body rolled, pitched by +-45/90 degrees or
    # yawed by +-45/90/180, scored per frame by the data terms; used where the best path over frames lowers the
    # clip's data energy by more than min_orientation_gain (a fraction), switching costing orientation_switch x the
    # median frame energy per radian.  Off by default: on the Horse's fall (benchmarks/RESULTS.md) it lowered the
    # loss and raised the 3D error
    orientations: bool = False
    # a kept init is one start: the fit also runs from the rest pose and keeps the lower final loss (twice the time)
    two_starts: bool = True
    orientation_switch: float = 0.5
    min_orientation_gain: float = 0.05


@dataclass
class FlipConfig:
    """Depth-flip search (fit/flip.py): per limb chain and frame, the mirror image of its swing across the image
    plane is tried and kept where the objective is lower.  On for rigs with limbs (legs, lateral limbs), off by itself
    for limbless bodies and for losses with no per-frame energy.
    """

    RANGES: ClassVar[dict] = {"at": (0.0, 1.0), "margin": (0.0, 1.0), "min_out_deg": (0.0, 90.0)}

    enabled: bool = True
    # when: fractions of the rendered phase (0 = its start, after the tracks-only pre-iterations; 0.5 = its middle);
    # a 0 also runs one at the start of the tracks-only phase, before it settles each limb on one side
    at: list[float] = field(default_factory=lambda: [0.0])
    margin: float = 1e-3  # a chain flips only where that lowers its frames' energy by more than this x the total
    min_out_deg: float = 5.0  # chains whose axis never leaves the image plane by this much are not tried


@dataclass
class GaitConfig:
    """Coupling of paired limbs (fit/gait.py): a walking or running animal's mirror-twin limbs move as mirror images
    of each other half a gait period apart.  Each limb chain's rotations are pulled toward its twin's, mirrored across
    the rig's mirror plane and shifted by half the period (from the tracks' velocity autocorrelation), weighted per
    frame by how hidden the limb is (its share of unseen track points), so limbs the camera sees keep their data.
    On by default; off by itself where the rig has no mirror pairs of limbs or the clip shows no clear period.
    """

    RANGES: ClassVar[dict] = {"weight": (0.0, 1e4), "min_correlation": (-1.0, 1.0), "min_periods": (0.0, 100.0),
                              "pair_tol": (0.0, 1.0), "min_lag": (1, 100000)}

    enabled: bool = True
    # x mean hidden-weighted |R_a(t) - M R_b(t +- P/2) M^T|_F^2 over pairs, frames and joints (benchmarks/RESULTS.md)
    weight: float = 1.0
    min_correlation: float = 0.3  # the velocity autocorrelation's peak at the period must reach this
    min_periods: float = 1.5  # ...and the clip must hold this many periods
    pair_tol: float = 0.05  # twins: a chain's mirrored rest joints within this x the diagonal of the other's
    min_lag: int = 2  # shortest period considered (frames)
    hold_twin: bool = True  # the twin's mirrored rotations are a fixed target: only the hidden limb of a term moves


@dataclass
class AbductionConfig:
    """Paired limbs abduct alike (fit/abduction.py): a limb seen against the body (its visible track points deep
    inside the mask) or hidden is pulled toward its mirror twin's sideways lift out of the sagittal plane (measured in
    the frame of the joint the limb hangs from, as a change from the rest pose) where the twin is seen along an
    outline, whatever the phase of their forward and back swing.  Resolves the sideways slide along the viewing ray
    that one view leaves free where the mask cannot place the limb.  Off by itself without a mirror plane, mirror
    pairs of limbs, legs, tracks or masks.
    """

    RANGES: ClassVar[dict] = {"weight": (0.0, 1e4), "pair_tol": (0.0, 1.0), "interior": (0.0, 1.0)}

    # off by default: better on the tuning cases and on RobotExpressive at azimuth 30 and running, but CesiumMan at
    # azimuth 30 went 1.79 -> 2.33 % (its near arm pulled toward a far arm the fit had over-abducted), CPU --quick,
    # benchmarks/results/bench_cpu_quick_twin_abduction.json (variants stage1 vs abduction)
    enabled: bool = False
    weight: float = 1.0  # x mean over pairs, frames of blind x seen x the squared gap of the abduction changes (rad)
    pair_tol: float = 0.05  # twins: a chain's mirrored rest joints within this x the diagonal of the other's
    interior: float = 0.03  # a track point deeper inside the mask than this x its bounding-box diagonal is off-outline


@dataclass
class MedialConfig:
    """Limb bones on the mask's medial axis (fit/medial.py): sample points along each limb bone, projected, are pulled
    toward the nearest pixel of the reference mask's skeleton, where the fit's z-buffer shows that limb, the mask is
    thin there (half-width <= ``thin`` x the limb's projected radius) and the skeleton pixel is within ``cap`` x that
    radius (at least ``min_cap_px``).  Off by itself without limb chains, masks or thin mask parts.
    """

    RANGES: ClassVar[dict] = {"weight": (0.0, 1e4), "samples": (1, 64), "thin": (0.0, 100.0), "cap": (0.0, 1000.0),
                              "min_cap_px": (0.0, 1000.0), "margin_px": (0.0, 1000.0),
                              "min_thin": (0.0, 1.0), "refresh_every": (1, 100000)}

    # off by default: it did not help on clips it was not tuned on (figures in benchmarks/RESULTS.md)
    enabled: bool = False
    weight: float = 1.0  # x mean over bone samples of the distance to the skeleton / image size (as the track term)
    samples: int = 4  # points per bone
    thin: float = 1.5  # the mask counts as thin where its half-width is at most this x the limb's projected radius
    cap: float = 4.0  # no pull from skeleton pixels farther than this x the projected radius (px)...
    min_cap_px: float = 3.0  # ...or than this many pixels, whichever is more
    margin_px: float = 1.0  # no pull within this distance (px) of the skeleton (its pixel grid)
    min_thin: float = 0.05  # off where fewer of the masks' skeleton pixels are thin for the limbs' rest radius
    refresh_every: int = 10  # re-derive the samples' visibility from the fit's z-buffer every N iterations
    # also in the tracks-only phase: from the rest pose the nearest skeleton branch is often the wrong one (the
    # twin leg's), which cost the synthetic walk at weight 1
    pre_phase: bool = False
    body_leaves: bool = False  # also the body chains ending in a leaf (a tail, a neck and head), not only limbs


@dataclass
class Stage1Config:
    """Joint-motion fit (Adam on per-frame 6D rotations and translations)."""

    # valid range of every numeric key (inclusive), checked at load (config.py check_ranges)
    RANGES: ClassVar[dict] = {
        "iterations": (1, 100000), "lr": (1e-9, 10.0), "lr_decay": (0.0, 1.0), "batch_frames": (0, 10000),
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
    batch_frames: int = 0  # frames per optimisation batch; 0: all frames on a GPU (as memory allows), 16 on CPU
    theta_hat_deg: float = 90.0  # joint rotation clip for L_reg
    weights: LossWeights = field(default_factory=LossWeights)
    pre_iterations: int = 100  # cheap tracks-only iterations before the rendered ones (skipped without tracks)
    cover_margin_px: float = 1.0  # the coverage term ignores empty mask pixels this close to a projected vertex
    track_robust: float = 0.0  # Cauchy scale of the track loss, fraction of the image size (0 = plain distance)
    # move mask edges so frame 0 matches the rendered rest mesh (fit/losses.py); no gain with the depth anchor on
    mask_calibration: bool = False
    # mean: posed vertices' mean depth; rigid: rest centroid moved by the root only; auto: mean where the mesh has one
    # mirror plane (paired limbs), rigid where it has none (a bending column moves its mean depth; RESULTS.md);
    # trunk: the mean depth of the vertices no limb chain carries (a limb's swing out of the image plane is free)
    depth_anchor_mode: str = "auto"
    # no anchor penalty within this fraction of the diagonal of the rest depth: a body's mean camera depth drifts
    # 0.4-1 % of the diagonal as its limbs swing (benchmarks/energy_diag.py); held exactly, the anchor made the fit
    # swing a limb toward the camera instead (bench_cpu_quick_depth_anchor_band.json)
    depth_anchor_free: float = 0.01
    # depth from one view: "auto" uses the no-sidestep prior (the centroid moves in the mesh's mirror plane) where
    # the mesh has exactly one upright mirror plane, is not an upright figure and the camera looks across the plane,
    # else the depth anchor
    depth_prior: str = "auto"  # auto | anchor | lateral | both
    lateral_prior: float = 3.0  # weight of the centroid's mean sideways drift (across the mirror plane) / diagonal
    lateral_parts: bool = True  # every joint's skin-weighted centroid moves in the plane, not only the whole mesh's
    lateral_mirror_tol: float = 0.02  # a mirror plane: the mirrored vertices lie this close (x diagonal) to the mesh
    lateral_unique_tol: float = 0.005  # ...and no upright plane 30+ degrees away mirrors it this well
    # auto: only where |camera view direction . lateral axis| >= this (about 20 degrees off the front)
    lateral_min_view: float = 0.35
    # auto: not where height / front-to-back length > this (upright bipeds sway sideways)
    lateral_max_upright: float = 1.5
    depth_anchor: float = 1.0  # weight of |mean camera depth - rest| / bbox diagonal (0 = off; see fit/losses.py)
    # re-derive track visibility from the fitted mesh's z-buffer every N iterations (0 = off)
    track_occlusion_every: int = 10
    track_occlusion_tol: float = 0.01  # a track point is hidden when a surface is this much nearer (x bbox diagonal)
    warmup: int = 10  # iterations of linear lr warm-up
    trans_lr_scale: float = 1.0  # translation lr = lr * this * bbox diagonal
    child_trans_scale: float = 0.0  # extra factor on non-root translations (0 = fixed bone lengths)
    max_rejects: int = 20  # stop after this many non-finite steps
    time_budget_s: float = 0.0  # stop early after this many seconds (0 = no limit)
    checkpoint_every: int = 25  # with a cache folder: save the fit's state every N iterations (0 = off), resume there
    articulation: ArticulationConfig = field(default_factory=ArticulationConfig)
    ground: GroundConfig = field(default_factory=GroundConfig)
    body_init: BodyInitConfig = field(default_factory=BodyInitConfig)
    flip: FlipConfig = field(default_factory=FlipConfig)
    gait: GaitConfig = field(default_factory=GaitConfig)
    medial: MedialConfig = field(default_factory=MedialConfig)
    abduction: AbductionConfig = field(default_factory=AbductionConfig)
