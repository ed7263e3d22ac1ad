"""io.gltf on every shared real asset: bind mesh, rig invariants, clips, and the delta convention
checked against an independent evaluation of the glTF spec formula (jointWorld(t) @ IBM @ v)."""
import os
import sys
import time

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import io_spec_eval as spec  # noqa: E402

from animamimic_addon import kinematics  # noqa: E402
from animamimic_addon.io import gltf  # noqa: E402
from animamimic_addon.records import Motion  # noqa: E402

ASSETS = ["khronos_CesiumMan", "khronos_Fox", "khronos_RiggedSimple", "quaternius_Horse", "quaternius_Snake",
          "quaternius_Trex", "quaternius_Wasp", "threejs_RobotExpressive"]

_cache = {}


def _load(assets_dir, name):
    if name not in _cache:
        _cache[name] = gltf.load_asset(str(assets_dir / f"{name}.glb"))
    return _cache[name]


@pytest.mark.parametrize("name", ASSETS)
def test_asset_loads_sane(assets_dir, name):
    a = _load(assets_dir, name)
    m = a.mesh
    assert m.n_vertices > 100 and m.n_faces > 100
    assert np.isfinite(m.vertices).all() and np.isfinite(m.normals).all()
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1, atol=1e-3)
    lo, hi = m.bbox()
    diag = m.diagonal()
    assert 0.5 < diag < 500, diag  # metres-ish (the Fox and T-rex are authored large)
    assert m.faces.min() >= 0 and m.faces.max() < m.n_vertices
    assert np.unique(m.faces).size == m.n_vertices  # no unused vertices
    assert m.color.shape == (m.n_faces, 3, 3) and m.color.min() >= 0 and m.color.max() <= 1
    assert m.part_ids.shape == (m.n_vertices,)
    rig = a.rig
    assert rig is not None
    rig.validate(m.n_vertices)  # names unique, parents topological, weights finite, sum 1
    assert (rig.parents < np.arange(rig.n_joints)).all()
    assert np.isfinite(rig.skin_weight).all() and (rig.skin_weight >= 0).all()
    assert np.allclose(rig.skin_weight.sum(1), 1, atol=1e-5)
    assert rig.skin_index.shape == (m.n_vertices, 4)
    R = rig.rest[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-4)  # rigid rest frames
    assert np.allclose(np.linalg.det(R), 1, atol=1e-4)
    # joints sit within (a margin of) the mesh's box
    heads = rig.heads
    assert (heads > lo - diag).all() and (heads < hi + diag).all()
    assert a.clips and all(c.duration_s > 0 and c.n_channels > 0 for c in a.clips)
    assert len({c.name for c in a.clips}) == len(a.clips)


def test_robot_morph_targets(assets_dir):
    robot = _load(assets_dir, "threejs_RobotExpressive")
    assert robot.morphs == ["Angry", "Surprised", "Sad"]
    W = gltf.sample_morph_weights(robot, "Wave", 24.0)
    assert W.shape[1] == 3 and np.isfinite(W).all()
    assert W.max() == 0  # the file's clips key the face weights at 0 (three.js drives them live)


def test_known_asset_facts(assets_dir):
    wasp = _load(assets_dir, "quaternius_Wasp")
    assert any("NaN" in w for w in wasp.warnings)
    robot = _load(assets_dir, "threejs_RobotExpressive")
    assert any("renormalised" in w for w in robot.warnings)
    # RobotExpressive: rigid parts bound with weight 1 to a single joint -> many loose parts
    assert robot.mesh.part_ids.max() + 1 > 20
    assert (robot.rig.skin_weight[:, 0] == 1).mean() > 0.5
    fox = _load(assets_dir, "khronos_Fox")
    assert fox.mesh.texture is not None and fox.mesh.uv.shape == (fox.mesh.n_faces, 3, 2)
    assert [c.name for c in fox.clips] == ["Survey", "Walk", "Run"]
    horse = _load(assets_dir, "quaternius_Horse")
    assert len(horse.clips) == 13 and horse.rig.n_joints >= 40
    # flat-colour materials: brown horse (display sRGB), not white
    assert horse.mesh.color.reshape(-1, 3).std(0).max() > 0.05


@pytest.mark.parametrize("name", ["khronos_CesiumMan", "khronos_Fox", "quaternius_Horse", "threejs_RobotExpressive",
                                  "quaternius_Trex"])
def test_y_up_to_z_up(assets_dir, name):
    """Standing characters: lowest point near the ground plane z ~ 0, height along +Z."""
    m = _load(assets_dir, name).mesh
    lo, hi = m.bbox()
    ext = hi - lo
    assert abs(lo[2]) < 0.05 * ext.max()  # feet on z = 0 (these files stand on the ground)
    if name in ("khronos_CesiumMan", "threejs_RobotExpressive"):
        assert ext[2] > 1.5 * ext[1]  # upright humanoid (the robot's bind pose is a T-pose: wide in x)
        # head above the feet: the top 10% of vertices are high in z
        assert np.percentile(m.vertices[:, 2], 99) > 0.8 * hi[2]
    cesium = _load(assets_dir, "khronos_CesiumMan").mesh
    assert 1.3 < cesium.bbox()[1][2] - cesium.bbox()[0][2] < 1.7  # a 1.5 m man


@pytest.mark.parametrize("name", ASSETS)
def test_sample_every_clip(assets_dir, name):
    a = _load(assets_dir, name)
    for c in a.clips:
        mo = gltf.sample_clip(a, c.name, 24.0)
        J = a.rig.n_joints
        assert mo.n_frames == int(np.floor(c.duration_s * 24 + 1e-6)) + 1
        assert mo.rotations.shape == (mo.n_frames, J, 3, 3) and mo.translations.shape == (mo.n_frames, J, 3)
        assert np.isfinite(mo.rotations).all() and np.isfinite(mo.translations).all()
        R = mo.rotations
        assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-4)
        assert mo.names == a.rig.names and mo.fps == 24.0
    # by index, fixed frame count, start offset
    mo = gltf.sample_clip(a, 0, 12.0, n_frames=5, start_s=0.1)
    assert mo.n_frames == 5


@pytest.mark.parametrize("name", ASSETS)
def test_delta_convention_matches_spec(assets_dir, name):
    """LBS(bind mesh, sampled Motion) == sum_j w_j jointWorld_j(t) IBM_j v at t = 0 and mid-clip."""
    a = _load(assets_dir, name)
    doc = spec.Doc(str(assets_dir / f"{name}.glb"))
    diag = a.mesh.diagonal()
    for ci, c in enumerate(a.clips[:4]):
        full = doc.channels(ci)
        chans = {n: {k: v for k, v in d.items() if k != "weights"} for n, d in full.items()}  # joints only
        t0 = doc.clip_start(ci)
        times = [0.0, round(c.duration_s * 0.5 * 24) / 24]
        mo = gltf.sample_clip(a, ci, 24.0)
        frames = [int(round(t * 24)) for t in times]
        sub = Motion(mo.fps, mo.rotations[frames], mo.translations[frames], names=mo.names)
        posed = kinematics.motion_vertices(a.rig, sub, a.mesh.vertices)
        for k, (t, f) in enumerate(zip(times, frames)):
            ref = spec.skinned_positions(doc, a.vertex_source, chans, t0 + f / 24.0)
            ok = np.isfinite(ref).all(1)
            assert ok.mean() > 0.99
            err = np.linalg.norm(posed[k][ok] - ref[ok], axis=1).max() / diag
            assert err < 1e-4, (c.name, t, err)
        # the full evaluation (morph targets + skinning) against the spec formula with morphs
        vm = gltf.sample_vertices(a, ci, 24.0)
        assert vm.positions.shape == (mo.n_frames, a.mesh.n_vertices, 3)
        for f in frames:
            ref = spec.skinned_positions(doc, a.vertex_source, full, t0 + f / 24.0)
            ok = np.isfinite(ref).all(1)
            assert np.linalg.norm(vm.positions[f][ok] - ref[ok], axis=1).max() / diag < 1e-4, (c.name, f)


def test_bind_pose_is_spec_pose_when_nodes_rest_at_bind(assets_dir):
    """Fox/CesiumMan: node rest TRS is the bind pose -> bind mesh == spec skinning with no animation."""
    for name in ("khronos_Fox", "khronos_CesiumMan", "khronos_RiggedSimple"):
        a = _load(assets_dir, name)
        doc = spec.Doc(str(assets_dir / f"{name}.glb"))
        ref = spec.skinned_positions(doc, a.vertex_source, {}, 0.0)
        assert np.abs(ref - a.mesh.vertices).max() < 1e-4 * a.mesh.diagonal(), name


def test_clip_motion_amount(assets_dir):
    horse = _load(assets_dir, "quaternius_Horse")
    idle = gltf.clip_motion_amount(horse, "AnimalArmature|Idle", 12)
    gallop = gltf.clip_motion_amount(horse, "AnimalArmature|Gallop", 12)
    assert 0 <= idle < 0.1 and gallop > idle
    # equals the mean displacement of a full LBS with the sampled Motion (all vertices)
    mo = gltf.sample_clip(horse, "AnimalArmature|Gallop", 12)
    P = kinematics.motion_vertices(horse.rig, mo, horse.mesh.vertices)
    full = np.linalg.norm(P - horse.mesh.vertices[None], axis=-1).mean() / horse.mesh.diagonal()
    exact = gltf.clip_motion_amount(horse, "AnimalArmature|Gallop", 12, max_vertices=10 ** 9)
    assert exact == pytest.approx(full, rel=1e-4)
    assert gallop == pytest.approx(full, rel=0.05)


def test_load_speed(assets_dir):
    t = time.perf_counter()
    for name in ASSETS:
        gltf.load_asset(str(assets_dir / f"{name}.glb"))
    assert time.perf_counter() - t < 10.0  # ~0.6 s on an idle 2-core machine


def test_unknown_clip_and_bad_fps(assets_dir):
    a = _load(assets_dir, "khronos_RiggedSimple")
    from animamimic_addon.errors import InputError

    with pytest.raises(InputError, match="no clip"):
        gltf.sample_clip(a, "nope", 24)
    with pytest.raises(InputError, match="no clip"):
        gltf.sample_clip(a, 7, 24)
    with pytest.raises(InputError, match="fps"):
        gltf.sample_clip(a, 0, 0)
