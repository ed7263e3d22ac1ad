"""io.gltf on small hand-built documents: interpolation modes, hierarchy above the skeleton,
matrix nodes, bind pose != rest pose, rigid parts, scale, weights repair, appearance, URIs."""
import os
import sys

import cv2
import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
import io_spec_eval as spec  # noqa: E402
from io_builder import Builder, quat  # noqa: E402

from animamimic_addon import kinematics  # noqa: E402
from animamimic_addon.io import gltf  # noqa: E402
from animamimic_addon.records import Motion  # noqa: E402


def _strip(n=12, length=3.0):
    """A thin quad strip along +y, (2n, 3) vertices and faces."""
    y = np.linspace(0, length, n)
    v = np.concatenate([np.stack([np.full(n, -0.1), y, np.zeros(n)], 1),
                        np.stack([np.full(n, 0.1), y, np.zeros(n)], 1)])
    f = []
    for i in range(n - 1):
        a, b, c, d = i, i + 1, n + i, n + i + 1
        f += [[a, c, b], [b, c, d]]
    return v.astype(np.float32), np.array(f)


def _chain_weights(v, length=3.0):
    """Blend of 3 joints at y = 0, 1, 2 -> (V, 4) joints/weights."""
    y = v[:, 1]
    w = np.stack([np.clip(1 - np.abs(y - k), 0, 1) for k in range(3)], 1)
    w[y >= 2, 2] = 1
    w = w / w.sum(1, keepdims=True)
    j = np.zeros((len(v), 4), np.uint16)
    j[:, :3] = [0, 1, 2]
    ww = np.zeros((len(v), 4), np.float32)
    ww[:, :3] = w
    return j, ww


def _world_chain(rot1=0.0):
    """Rest worlds of J0 (origin), J1 (y=1, optionally rotated about z), J2 (y=2 in J1's frame)."""
    def M(t, q):
        out = np.eye(4)
        from scipy.spatial.transform import Rotation

        out[:3, :3] = Rotation.from_quat(q).as_matrix()
        out[:3, 3] = t
        return out

    J0 = M([0, 0, 0], [0, 0, 0, 1])
    J1 = J0 @ M([0, 1, 0], quat([0, 0, 1], rot1))
    J2 = J1 @ M([0, 1, 0], [0, 0, 0, 1])
    return np.stack([J0, J1, J2])


def build_chain(tmp_path, bind_differs=False, scale_anim=False, name="chain.glb", prop=True):
    b = Builder()
    mover = b.node(root=True, name="Mover", translation=[0.5, 0, 0])
    j0 = b.node(parent=mover, name="J0")
    j1 = b.node(parent=j0, name="J1", translation=[0, 1, 0])
    m = np.eye(4)
    m[:3, 3] = [0, 1, 0]
    j2 = b.node(parent=j1, name="J2", matrix=m.T.reshape(-1).tolist())
    v, f = _strip()
    jj, ww = _chain_weights(v)
    W = _world_chain(0.5 if bind_differs else 0.0)
    W = np.linalg.inv(np.diag([1, 1, 1, 1.0])) @ W
    mover_rest = np.eye(4)
    mover_rest[:3, 3] = [0.5, 0, 0]
    ibm = np.linalg.inv(mover_rest @ W)
    if bind_differs:
        # the authored vertices follow the bent bind pose: bend the strip above y=1 by 0.5 rad
        vb = v.astype(float).copy()
        up = vb[:, 1] > 1
        c, s = np.cos(0.5), np.sin(0.5)
        rel = vb[up] - [0, 1, 0]
        vb[up] = rel @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0, 1, 0]
        v = (vb + [0.5, 0, 0]).astype(np.float32)
    else:
        v = v + np.float32([0.5, 0, 0])
    mesh = b.mesh(v, f, jj, ww)
    sk = b.skin([j0, j1, j2], ibm)
    b.node(root=True, name="Skinned", mesh=mesh, skin=sk)
    # a rigid prop under the animated (non-joint) Mover node
    if prop:
        pv = np.array([[0, 0, 1], [0.2, 0, 1], [0, 0.2, 1]], np.float32)
        b.node(parent=mover, name="Prop", mesh=b.mesh(pv, [[0, 1, 2]]), translation=[0, 0, 0.5])
    t = np.array([0, 0.5, 1.0])
    chans = [
        (mover, "translation", t, [[0.5, 0, 0], [1.0, 0.2, 0], [0.5, 0.4, 0.1]], "LINEAR"),
        # CUBICSPLINE: (in-tangent, value, out-tangent) per key
        (j0, "rotation", t, np.array([[0, 0, 0, 0], quat([1, 0, 0], 0.0), [0, 0, 0.3, 0],
                                      [0, 0, 0.2, 0], quat([0, 0, 1], 0.6), [0, 0, -0.2, 0],
                                      [0, 0, 0, 0], quat([0, 1, 0], 0.3), [0, 0, 0, 0]]), "CUBICSPLINE"),
        (j1, "rotation", t, [quat([0, 0, 1], 0.0), quat([0, 0, 1], -0.8), quat([1, 0, 0], 0.4)], "STEP"),
        (j1, "translation", t, [[0, 1, 0], [0, 1.2, 0], [0, 1, 0]], "LINEAR"),
    ]
    if scale_anim:
        chans.append((j1, "scale", t, [[1, 1, 1], [1.5, 1.5, 1.5], [1, 1, 1]], "LINEAR"))
        chans.append((j2, "scale", t, [[1, 1, 1], [2, 2, 2], [1, 1, 1]], "LINEAR"))  # matrix node: ignored
    b.animation(chans, name="Move")
    b.animation([(j1, "rotation", [0.2, 0.7], [quat([0, 0, 1], 0.0), quat([0, 0, 1], 1.0)], "LINEAR")], name="Bend")
    return b.write_glb(tmp_path / name)


def _check_against_spec(path, asset, clip_index, times):
    doc = spec.Doc(path)
    chans = doc.channels(clip_index)
    start = doc.clip_start(clip_index)
    fps = 10.0
    mo = gltf.sample_clip(asset, clip_index, fps)
    posed = kinematics.motion_vertices(asset.rig, mo, asset.mesh.vertices)
    errs = []
    for k in range(mo.n_frames):
        ref = spec.skinned_positions(doc, asset.vertex_source, chans, start + k / fps)
        errs.append(np.abs(posed[k] - ref).max())
    return max(errs)


@pytest.mark.parametrize("bind_differs", [False, True])
def test_chain_all_interpolations_match_spec(tmp_path, bind_differs):
    p = build_chain(tmp_path, bind_differs=bind_differs)
    a = gltf.load_asset(p)
    assert a.rig.names == ["Mover", "J0", "J1", "J2"]  # Mover carries the rigid prop -> a joint
    assert list(a.rig.parents) == [-1, 0, 1, 2]
    assert [c.name for c in a.clips] == ["Move", "Bend"]
    assert a.clips[0].duration_s == pytest.approx(1.0) and a.clips[0].n_channels == 4
    assert a.clips[1].duration_s == pytest.approx(0.5)  # clip time range starts at its first key
    for ci in range(2):
        assert _check_against_spec(p, a, ci, None) < 1e-5
    # bind mesh = authored vertices (IBM bind pose), converted to Z-up: y_g -> z_b
    v = spec.Doc(p).acc(0)
    skinned = a.vertex_source[:, 0] == 4
    assert np.allclose(a.mesh.vertices[skinned], (v[a.vertex_source[skinned, 3]] @ spec.C.T), atol=1e-6)
    if bind_differs:
        assert any("not the bind pose" in w for w in a.warnings)
        # the joint J2's rest frame follows the bent bind pose (rotated 0.5 rad about the glTF z axis)
        R = a.rig.rest[3, :3, :3]
        assert np.allclose(spec.C.T @ R, _world_chain(0.5)[2, :3, :3], atol=1e-5)  # G_b = C @ G_g


def test_animated_node_above_skeleton_folded_into_root(tmp_path):
    p = build_chain(tmp_path, prop=False, name="noprop.glb")
    a = gltf.load_asset(p)
    assert a.rig.names == ["J0", "J1", "J2"]  # Mover is no joint: its motion goes into J0's delta
    assert _check_against_spec(p, a, 0, None) < 1e-5
    mo = gltf.sample_clip(a, "Move", 10.0)
    assert np.abs(mo.translations[:, 0]).max() > 0.3  # Mover's translation shows up on the root


def test_looped_clip_plays_again_from_its_start(tmp_path):
    a = gltf.load_asset(build_chain(tmp_path))
    once = gltf.sample_clip(a, "Move", 10.0)
    n = once.n_frames
    twice = gltf.sample_clip(a, "Move", 10.0, 2 * n, loop=True)
    assert twice.n_frames == 2 * n
    c = next(c for c in a.clips if c.name == "Move")
    k = int(round(c.duration_s * 10.0))  # frames per cycle: frame k is the start again
    assert np.allclose(twice.translations[k:k + n - 1], once.translations[:n - 1], atol=1e-5)
    held = gltf.sample_clip(a, "Move", 10.0, 2 * n)
    assert np.allclose(held.translations[-1], once.translations[-1], atol=1e-5)  # without loop: the end held


def test_unanimated_joints_identity_delta(tmp_path):
    a = gltf.load_asset(build_chain(tmp_path))
    mo = gltf.sample_clip(a, "Bend", 10.0)
    # J2 is not animated and its nodes rest at the bind pose -> identity delta
    assert np.allclose(mo.rotations[:, 3], np.eye(3), atol=1e-6)
    assert np.allclose(mo.translations[:, 3], 0, atol=1e-6)
    # Mover/J0 not animated in "Bend" either
    assert np.allclose(mo.rotations[:, :2], np.eye(3), atol=1e-6)


def test_animated_scale_warns(tmp_path):
    a = gltf.load_asset(build_chain(tmp_path, scale_anim=True))
    mo = gltf.sample_clip(a, "Move", 10.0)
    assert np.isfinite(mo.rotations).all()
    assert any("animated scale" in w for w in a.warnings)
    assert any("given by a matrix" in w for w in a.warnings)
    R = mo.rotations
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-5)


def test_node_scale_folded_exactly(tmp_path):
    """FBX2glTF style: armature node with scale 100 and a -90 deg rotation; skinning stays exact."""
    b = Builder()
    arm = b.node(root=True, name="Armature", scale=[100, 100, 100], rotation=quat([1, 0, 0], -np.pi / 2).tolist())
    j0 = b.node(parent=arm, name="Root")
    j1 = b.node(parent=j0, name="Tip", translation=[0, 0.01, 0])
    v, f = _strip(6, 0.02)
    jj = np.zeros((len(v), 4), np.uint16)
    jj[:, 1] = 1
    ww = np.zeros((len(v), 4), np.float32)
    ww[:, 0] = 1 - np.clip(v[:, 1] / 0.02, 0, 1)
    ww[:, 1] = 1 - ww[:, 0]
    Wa = gltf.trs_matrix(np.zeros(3), quat([1, 0, 0], -np.pi / 2), np.full(3, 100.0))
    T1 = np.eye(4)
    T1[:3, 3] = [0, 0.01, 0]
    ibm = np.linalg.inv(np.stack([Wa, Wa @ T1]))
    vw = (v @ Wa[:3, :3].T).astype(np.float32)  # vertices authored in world units
    mesh = b.mesh(vw, f, jj, ww)
    b.node(root=True, name="Body", mesh=mesh, skin=b.skin([j0, j1], ibm))
    b.animation([(j1, "rotation", [0, 1], [quat([0, 0, 1], 0), quat([0, 0, 1], 1.2)], "LINEAR"),
                 (arm, "translation", [0, 1], [[0, 0, 0], [0, 1, 0]], "LINEAR")], name="A")
    p = b.write_glb(tmp_path / "scaled.glb")
    a = gltf.load_asset(p)
    assert np.allclose(a.rig.rest[:, :3, :3] @ np.swapaxes(a.rig.rest[:, :3, :3], -1, -2), np.eye(3), atol=1e-5)
    assert a.mesh.diagonal() == pytest.approx(np.linalg.norm(vw.max(0) - vw.min(0)), rel=1e-5)
    assert _check_against_spec(p, a, 0, None) < 1e-4
    assert not any("animated scale" in w for w in a.warnings)


def test_weights_repaired(tmp_path):
    b = Builder()
    j0 = b.node(root=True, name="A")
    j1 = b.node(parent=j0, name="B", translation=[0, 1, 0])
    v, f = _strip(8, 2.0)
    jj, ww = _chain_weights(v)
    jj[:, 2] = 1
    ww[0] = [np.nan, 0.5, 0, 0]  # NaN -> zeroed, rest renormalised
    ww[1] = [0, 0, 0, 0]  # empty -> nearest weighted vertex
    ww[2] = [2, 2, 0, 0]  # sums to 4 -> renormalised
    ww[3] = [-0.5, 1, 0, 0]  # negative -> zeroed
    jj = np.minimum(jj, 1)
    ibm = np.linalg.inv(_world_chain()[:2])
    b.node(root=True, mesh=b.mesh(v, f, jj, ww), skin=b.skin([j0, j1], ibm))
    a = gltf.load_asset(b.write_glb(tmp_path / "w.glb"))
    a.rig.validate(a.mesh.n_vertices)
    W = a.rig.dense_weights()
    src = a.vertex_source[:, 3]
    row = {int(s): i for i, s in enumerate(src)}
    assert W[row[0]] == pytest.approx([0, 1])
    assert W[row[2]] == pytest.approx([0.5, 0.5])
    assert W[row[3]] == pytest.approx([0, 1])
    assert W[row[1]].sum() == pytest.approx(1)
    text = " ".join(a.warnings)
    assert "NaN" in text and "no usable skin weight" in text and "renormalised" in text


def test_eight_influences_top4(tmp_path):
    b = Builder()
    joints = [b.node(root=True, name="R")]
    for k in range(7):
        joints.append(b.node(parent=joints[-1], name=f"J{k}", translation=[0, 0.1, 0]))
    v, f = _strip(4, 0.5)
    n = len(v)
    w0 = np.tile(np.float32([0.3, 0.02, 0.2, 0.01]), (n, 1))
    w1 = np.tile(np.float32([0.25, 0.03, 0.15, 0.04]), (n, 1))
    j0 = np.tile(np.uint16([0, 1, 2, 3]), (n, 1))
    j1 = np.tile(np.uint16([4, 5, 6, 7]), (n, 1))
    extra = {"JOINTS_1": b.accessor(j1), "WEIGHTS_1": b.accessor(w1)}
    Ws = [np.eye(4) for _ in range(8)]
    for k in range(1, 8):
        Ws[k] = Ws[k - 1].copy()
        Ws[k][1, 3] += 0.1
    mesh = b.mesh(v, f, j0, w0, extra=extra)
    b.node(root=True, mesh=mesh, skin=b.skin(joints, np.linalg.inv(np.stack(Ws))))
    a = gltf.load_asset(b.write_glb(tmp_path / "w8.glb"))
    W = a.rig.dense_weights()
    top = np.array([0.3, 0.25, 0.2, 0.15])
    assert np.allclose(np.sort(W[0])[::-1][:4], top / top.sum(), atol=1e-6)
    assert (W[0] > 0).sum() == 4


def test_static_mesh_no_rig_and_rigid_animation(tmp_path):
    b = Builder()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    b.node(root=True, name="Static", mesh=b.mesh(v, f), translation=[0, 2, 0])
    a = gltf.load_asset(b.write_glb(tmp_path / "static.glb"))
    assert a.rig is None and a.clips == []
    assert a.mesh.vertices[:, 2].min() == pytest.approx(2.0)  # glTF y = 2 -> Blender z = 2
    with pytest.raises(gltf.InputError, match="no rig"):
        gltf.sample_clip(a, 0, 24)
    # the same tetrahedron, animated as a rigid node (no skin) -> one-joint rig
    spin = b.node(root=True, name="Spinner", mesh=0)
    b.animation([(spin, "rotation", [0, 1], [quat([0, 1, 0], 0), quat([0, 1, 0], 2.0)], "LINEAR")], name="Spin")
    p = b.write_glb(tmp_path / "rigid.glb")
    a = gltf.load_asset(p)
    assert sorted(a.rig.names) == ["Spinner", "Static"]  # the static mesh gets its own static joint
    assert any("static top-level" in w for w in a.warnings)
    assert _check_against_spec(p, a, 0, None) < 1e-5


def _png(img_rgb):
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img_rgb, cv2.COLOR_RGB2BGR))
    assert ok
    return buf.tobytes()


def _textured_doc(b, img_bytes, factor=(1, 1, 1, 1), external=None):
    tex_img = {"uri": external} if external else None
    if tex_img is None:
        b.blob += b"\0" * (-len(b.blob) % 4)
        off = len(b.blob)
        b.blob += img_bytes
        b.j["bufferViews"].append({"buffer": 0, "byteOffset": off, "byteLength": len(img_bytes)})
        tex_img = {"bufferView": len(b.j["bufferViews"]) - 1, "mimeType": "image/png"}
    b.j["images"] = [tex_img]
    b.j["textures"] = [{"source": 0}]
    b.j["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}, "baseColorFactor": list(factor)}},
                        {"pbrMetallicRoughness": {"baseColorFactor": [0.2, 0.5, 1.0, 1.0]}}]
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    uv = np.array([[0.1, 0.1], [0.9, 0.1], [0.1, 0.9]], np.float32)  # glTF: v = 0 at the top
    m0 = b.mesh(v, [[0, 1, 2]], material=0, extra={"TEXCOORD_0": b.accessor(uv)})
    col = np.array([[1, 0.5, 0.25, 1]] * 3, np.float32)
    m1 = b.mesh(v + 2, [[0, 1, 2]], material=1, extra={"COLOR_0": b.accessor(col)})
    b.node(root=True, mesh=m0)
    b.node(root=True, mesh=m1)


def _sample(tex, uv):
    """Nearest texel of Blender-style uv (v up) on a row-0-top texture."""
    H, W = tex.shape[:2]
    x = int(np.clip(uv[0] * W, 0, W - 1))
    y = int(np.clip((1 - uv[1]) * H, 0, H - 1))
    return tex[y, x]


def test_texture_uv_flip_colour_and_white_strip(tmp_path):
    img = np.zeros((8, 8, 3), np.uint8)
    img[:4] = [255, 0, 0]  # top half red
    img[4:] = [0, 0, 255]  # bottom half blue
    b = Builder()
    _textured_doc(b, _png(img))
    a = gltf.load_asset(b.write_glb(tmp_path / "tex.glb"))
    m = a.mesh
    assert m.texture.shape[1] == 8 and m.texture.shape[0] > 8  # white strip appended
    f_tex = int(np.nonzero(a.vertex_source[m.faces[:, 0], 1] == 0)[0][0])
    f_col = 1 - f_tex
    # glTF uv (0.1, 0.1) is near the top -> red; (0.1, 0.9) near the bottom -> blue
    assert _sample(m.texture, m.uv[f_tex, 0]) == pytest.approx([1, 0, 0])
    assert _sample(m.texture, m.uv[f_tex, 2]) == pytest.approx([0, 0, 1])
    # untextured face samples white and carries factor * COLOR_0 in display sRGB
    for k in range(3):
        assert _sample(m.texture, m.uv[f_col, k]) == pytest.approx([1, 1, 1])
    lin = np.array([0.2, 0.5, 1.0]) * np.array([1, 0.5, 0.25])
    assert m.color[f_col, 0] == pytest.approx(gltf.linear_to_srgb(lin), abs=1e-5)
    assert m.color[f_tex, 0] == pytest.approx([1, 1, 1])


def test_gltf_external_files_and_data_uri(tmp_path):
    img = np.full((4, 4, 3), 200, np.uint8)
    (tmp_path / "sub").mkdir()
    (tmp_path / "sub" / "t.png").write_bytes(_png(img))
    b = Builder()
    _textured_doc(b, None, external="sub/t.png")
    p = b.write_gltf(tmp_path / "ext.gltf", bin_uri="ext%20data.bin")
    os.rename(tmp_path / "ext%20data.bin", tmp_path / "ext data.bin")
    a = gltf.load_asset(p)
    assert a.mesh.texture is not None and a.mesh.texture[0, 0] == pytest.approx([200 / 255] * 3)
    b2 = Builder()
    _textured_doc(b2, _png(img))
    a2 = gltf.load_asset(b2.write_gltf(tmp_path / "inline.gltf", data_uri=True))
    assert a2.mesh.n_faces == 2


def test_sparse_accessor_and_negative_scale(tmp_path):
    b = Builder()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    f = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    mi = b.mesh(v, f)
    pos = b.j["meshes"][mi]["primitives"][0]["attributes"]["POSITION"]
    idx = b.accessor(np.array([3], np.uint32))
    val = b.accessor(np.array([[0, 0, 2]], np.float32))
    b.j["accessors"][pos]["sparse"] = {"count": 1, "indices": {"bufferView": b.j["accessors"][idx]["bufferView"],
                                                                "componentType": 5125},
                                       "values": {"bufferView": b.j["accessors"][val]["bufferView"]}}
    b.node(root=True, mesh=mi, scale=[-1, 1, 1])
    a = gltf.load_asset(b.write_glb(tmp_path / "sparse.glb"))
    m = a.mesh
    assert m.vertices[:, 1].min() == pytest.approx(-2.0)  # glTF z = 2 -> Blender y = -2
    # mirrored node: winding flipped so face normals still point outwards (away from the centroid)
    c = m.vertices.mean(0)
    fn = np.cross(m.vertices[m.faces[:, 1]] - m.vertices[m.faces[:, 0]],
                  m.vertices[m.faces[:, 2]] - m.vertices[m.faces[:, 0]])
    fc = m.vertices[m.faces].mean(1)
    assert ((fn * (fc - c)).sum(1) > 0).all()
    assert ((m.normals * (m.vertices - c)).sum(1) > 0).all()


def test_parts_weld_coincident_positions(tmp_path):
    b = Builder()
    # two triangles sharing an edge by position only (split vertices), plus a separate triangle
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0],
                  [5, 5, 5], [6, 5, 5], [5, 6, 5]], np.float32)
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 2], [3, 5, 4], [6, 7, 8]]))
    m = gltf.load_asset(b.write_glb(tmp_path / "parts.glb")).mesh
    assert m.part_ids.max() == 1
    assert len(set(m.part_ids[:6])) == 1 and m.part_ids[6] != m.part_ids[0]


def test_motion_convention_records(tmp_path):
    """Motion deltas reproduce FK globals: rest_local @ [R|t] chain == sampled joint worlds."""
    a = gltf.load_asset(build_chain(tmp_path))
    mo = gltf.sample_clip(a, "Move", 10.0)
    import torch

    rl = torch.as_tensor(a.rig.rest_local(), dtype=torch.float64)
    G = kinematics.forward_kinematics(a.rig.parents, rl, torch.as_tensor(mo.rotations, dtype=torch.float64),
                                      torch.as_tensor(mo.translations, dtype=torch.float64)).numpy()
    doc = spec.Doc(str(tmp_path / "chain.glb"))
    ch = doc.channels(0)
    for k in (0, 3, 7, 10):
        W = spec.worlds(doc, ch, k / 10.0)
        for j, n in enumerate(a.rig.meta["nodes"]):
            pos = spec.C @ W[n][:3, 3]
            assert np.allclose(G[k, j, :3, 3], pos, atol=1e-5)
    sub = Motion(10.0, mo.rotations[:1], mo.translations[:1])
    assert kinematics.motion_vertices(a.rig, sub, a.mesh.vertices).shape == (1, a.mesh.n_vertices, 3)


def test_texture_limits_and_undecodable(tmp_path, monkeypatch):
    img = np.zeros((16, 32, 3), np.uint8)
    img[:, :16] = [255, 255, 255]
    monkeypatch.setattr(gltf, "MAX_TEXTURE_SIDE", 16)
    b = Builder()
    _textured_doc(b, _png(img))
    a = gltf.load_asset(b.write_glb(tmp_path / "big.glb"))
    assert max(a.mesh.texture.shape[:2]) <= 16 + 2 and any("downscaled" in w for w in a.warnings)
    # a PNG whose header claims far more pixels than the cap is never handed to the decoder (bomb)
    bomb = bytearray(_png(img))
    bomb[16:24] = (100000).to_bytes(4, "big") * 2
    b = Builder()
    _textured_doc(b, bytes(bomb))
    a = gltf.load_asset(b.write_glb(tmp_path / "bomb.glb"))
    assert a.mesh.texture is None and any("too large to decode" in w for w in a.warnings)
    b = Builder()
    _textured_doc(b, b"\x89PNG not really")
    a = gltf.load_asset(b.write_glb(tmp_path / "junk.glb"))
    assert a.mesh.texture is None and a.mesh.uv is None and any("could not decode" in w for w in a.warnings)


@pytest.mark.parametrize("interp", ["LINEAR", "STEP", "CUBICSPLINE"])
def test_morph_targets(tmp_path, interp):
    """Morph-only animation (no skin): clips listed, sample_vertices applies the weights; with a skin
    the morphs go before skinning."""
    b = Builder()
    v, f = _strip(6, 1.0)
    d0 = np.zeros_like(v)
    d0[:, 2] = 0.5  # target 0 lifts glTF z (Blender -y)
    d1 = np.zeros_like(v)
    d1[:, 0] = v[:, 1]  # target 1 shears
    mi = b.mesh(v, f)
    b.j["meshes"][mi]["primitives"][0]["targets"] = [{"POSITION": b.accessor(d0)}, {"POSITION": b.accessor(d1)}]
    b.j["meshes"][mi]["weights"] = [0.25, 0.0]
    b.j["meshes"][mi]["extras"] = {"targetNames": ["lift", "shear"]}
    n = b.node(root=True, name="M", mesh=mi, translation=[0, 1, 0])
    t = np.array([0.0, 0.5, 1.0])
    w = np.array([[0, 0], [1, 0.5], [0.2, 1]], np.float32)
    if interp == "CUBICSPLINE":
        vals = np.stack([np.zeros_like(w), w, np.zeros_like(w)], 1).reshape(-1)
    else:
        vals = w.reshape(-1)
    b.animation([(n, "weights", t, vals, interp)], name="Morph")
    p = b.write_glb(tmp_path / "morph.glb")
    a = gltf.load_asset(p)
    assert a.rig is None and [c.name for c in a.clips] == ["Morph"] and a.morphs == ["lift", "shear"]
    vm = gltf.sample_vertices(a, "Morph", 10.0)
    W = gltf.sample_morph_weights(a, "Morph", 10.0)
    assert vm.positions.shape == (11, a.mesh.n_vertices, 3) and W.shape == (11, 2)
    doc = spec.Doc(p)
    ch = doc.channels(0)
    for k in range(11):
        ref = spec.skinned_positions(doc, a.vertex_source, ch, k / 10.0)
        assert np.abs(vm.positions[k] - ref).max() < 1e-5, k
    with pytest.raises(gltf.InputError, match="no rig"):
        gltf.sample_clip(a, 0, 10)


def test_morph_before_skinning(tmp_path):
    p = build_chain(tmp_path, name="chain_m.glb", prop=False)
    from io_builder import join_glb, split_glb

    j, bn = split_glb(open(p, "rb").read())
    nv = j["accessors"][j["meshes"][0]["primitives"][0]["attributes"]["POSITION"]]["count"]
    d = np.zeros((nv, 3), np.float32)
    d[:, 2] = 0.3
    off = len(bn) + (-len(bn) % 4)
    bn = bn + b"\0" * (off - len(bn)) + d.tobytes()
    j["buffers"][0]["byteLength"] = len(bn)
    j["bufferViews"].append({"buffer": 0, "byteOffset": off, "byteLength": d.nbytes})
    j["accessors"].append({"bufferView": len(j["bufferViews"]) - 1, "componentType": 5126, "count": nv, "type": "VEC3"})
    j["meshes"][0]["primitives"][0]["targets"] = [{"POSITION": len(j["accessors"]) - 1}]
    j["meshes"][0]["weights"] = [0.7]
    q = tmp_path / "chain_morph.glb"
    q.write_bytes(join_glb(j, bn))
    a = gltf.load_asset(str(q))
    doc = spec.Doc(str(q))
    ch = doc.channels(0)
    vm = gltf.sample_vertices(a, "Move", 10.0)
    for k in range(0, 11, 2):
        ref = spec.skinned_positions(doc, a.vertex_source, ch, k / 10.0)
        assert np.abs(vm.positions[k] - ref).max() < 1e-5, k
