"""Bad input at the engine's entry points: each case is a one-line errors.InputError naming the
input, or a documented warning, never a traceback, a hang or NaN.  (batch.py and the Blender
operators are covered in test_batch_inputs.py / test_blender_inputs.py.)"""
from __future__ import annotations

import json

import numpy as np
import pytest
from robustness_kit import DEMO_GLB as GLB
from robustness_kit import join_glb, one_line, split_glb, tiny_config, write_png

from animamimic_addon import config as cfgmod
from animamimic_addon.errors import InputError
from animamimic_addon.io import frames as frames_io
from animamimic_addon.io import gltf, meshfile
from animamimic_addon.records import Frames, Rig

# ----------------------------------------------------------------------------- helpers


def as_gltf(tmp_path, mutate, name="m.gltf"):
    """The demo GLB as .gltf + .bin in tmp_path, JSON mutated by ``mutate(j)``."""
    j, bn = split_glb(GLB)
    (tmp_path / "m.bin").write_bytes(bn)
    j["buffers"][0]["uri"] = "m.bin"
    mutate(j)
    p = tmp_path / name
    p.write_text(json.dumps(j))
    return p


def expect_input_error(fn, *args, names=None, pattern="", **kw) -> str:
    with pytest.raises(InputError) as ei:
        fn(*args, **kw)
    msg = one_line(str(ei.value))
    if names is not None:
        assert str(names) in msg, msg
    assert pattern.lower() in msg.lower(), msg
    return msg


def write_obj(path, V, F):
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in np.asarray(V, float).tolist()]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(F, int).tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path


def box():
    import trimesh

    m = trimesh.creation.box((0.5, 0.3, 0.8))
    return np.asarray(m.vertices), np.asarray(m.faces)


# ----------------------------------------------------------------------------- mesh files

def test_truncated_glb(tmp_path):
    p = tmp_path / "cut.glb"
    p.write_bytes(GLB[: len(GLB) // 3])
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_wrong_magic(tmp_path):
    p = tmp_path / "magic.glb"
    p.write_bytes(b"gLTX" + GLB[4:])
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_json_syntax_error(tmp_path):
    j, bn = split_glb(GLB)
    data = bytearray(join_glb(j, bn))
    data[20:21] = b"["  # '{' -> '[' : the JSON no longer parses
    p = tmp_path / "json.glb"
    p.write_bytes(bytes(data))
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_json_not_gltf(tmp_path):
    p = tmp_path / "x.gltf"
    p.write_text('{"hello": [1, 2, 3]}')
    expect_input_error(meshfile.load_mesh, str(p), names=p)


@pytest.mark.parametrize("uri", ["../outside.bin", "/etc/passwd", "file:///etc/passwd", "http://example.com/m.bin"])
def test_buffer_uri_outside_refused(tmp_path, uri):
    (tmp_path / "outside.bin").write_bytes(split_glb(GLB)[1])
    sub = tmp_path / "sub"
    sub.mkdir()

    def mutate(j):
        j["buffers"][0]["uri"] = uri

    p = as_gltf(sub, mutate)
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_image_uri_outside_refused_or_warned(tmp_path):
    """An image URI escaping the folder is never read: an error naming it, or a warning and no texture."""
    secret = tmp_path / "secret.png"
    write_png(secret, np.ones((4, 4, 3)))
    sub = tmp_path / "sub"
    sub.mkdir()

    j, bn = split_glb(GLB)
    prim = j["meshes"][0]["primitives"][0]
    n = j["accessors"][prim["attributes"]["POSITION"]]["count"]
    bn = bn + b"\0" * (-len(bn) % 4)
    j["bufferViews"].append({"buffer": 0, "byteOffset": len(bn), "byteLength": n * 8})
    j["accessors"].append({"bufferView": len(j["bufferViews"]) - 1, "componentType": 5126, "count": n,
                           "type": "VEC2"})
    bn += np.zeros((n, 2), np.float32).tobytes()
    j["buffers"][0] = {"uri": "m.bin", "byteLength": len(bn)}
    (sub / "m.bin").write_bytes(bn)
    for pr in j["meshes"][0]["primitives"]:
        pr["attributes"]["TEXCOORD_0"] = len(j["accessors"]) - 1
    j["images"] = [{"uri": "../secret.png"}]
    j["textures"] = [{"source": 0}]
    for m in j["materials"]:
        m.setdefault("pbrMetallicRoughness", {})["baseColorTexture"] = {"index": 0}
    p = sub / "m.gltf"
    p.write_text(json.dumps(j))
    try:
        asset = gltf.load_asset(str(p))
    except InputError as e:
        assert "secret.png" in one_line(str(e))
    else:
        assert asset.mesh.texture is None
        assert any("secret.png" in w for w in asset.warnings), asset.warnings


def test_data_uri_absurd_size(tmp_path, monkeypatch):
    monkeypatch.setattr(gltf, "MAX_DATA_URI_BYTES", 1024)
    import base64

    j, bn = split_glb(GLB)
    j["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bn).decode()
    p = tmp_path / "d.gltf"
    p.write_text(json.dumps(j))
    expect_input_error(gltf.load_asset, str(p), names=p, pattern="limit")


def test_accessor_out_of_range(tmp_path):
    def mutate(j):
        for a in j["accessors"]:
            a["count"] = a["count"] * 1000

    p = as_gltf(tmp_path, mutate)
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_index_out_of_range(tmp_path):
    V, F = box()
    F = F.copy()
    F[0, 0] = 999
    p = write_obj(tmp_path / "idx.obj", V, F)
    with pytest.raises(InputError) as ei:
        meshfile.load_mesh(str(p))
    assert str(p) in one_line(str(ei.value))


def test_zero_faces(tmp_path):
    p = tmp_path / "nofaces.obj"
    p.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\n")
    expect_input_error(meshfile.load_mesh, str(p), names=p)


@pytest.mark.parametrize("bad", ["nan", "inf"])
def test_nonfinite_vertices(tmp_path, bad):
    V, F = box()
    text = write_obj(tmp_path / "a.obj", V, F).read_text().splitlines()
    text[0] = f"v {bad} 0 0"
    p = tmp_path / f"{bad}.obj"
    p.write_text("\n".join(text) + "\n")
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_all_faces_degenerate(tmp_path):
    V = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0.0]])
    F = np.array([[0, 1, 2], [1, 2, 3], [0, 0, 1]])
    p = write_obj(tmp_path / "flat.obj", V, F)
    expect_input_error(meshfile.load_mesh, str(p), names=p)


def test_some_faces_degenerate_are_dropped(tmp_path):
    V, F = box()
    F2 = np.concatenate([F, [[0, 0, 1], [2, 2, 2]]])
    m = meshfile.load_mesh(str(write_obj(tmp_path / "deg.obj", V, F2)))
    assert len(m.faces) == len(F) and np.isfinite(m.vertices).all()


def test_mesh_folder_and_unknown_format(tmp_path):
    expect_input_error(meshfile.load_mesh, str(tmp_path), names=tmp_path)
    p = tmp_path / "m.xyz"
    p.write_text("1 2 3\n")
    expect_input_error(meshfile.load_mesh, str(p), names=p, pattern="unsupported")


def test_non_manifold_soup_rigs(tmp_path):
    """Two interpenetrating boxes plus a stray triangle and a duplicated face: rigged, valid weights."""
    from animamimic_addon.records import Mesh
    from animamimic_addon.rig import make_rig

    V1, F1 = box()
    V2 = V1 * [2.5, 0.4, 0.4] + [0.3, 0, 0.2]
    V3 = np.array([[2, 2, 2], [2.1, 2, 2], [2, 2.1, 2.0]])
    V = np.concatenate([V1, V2, V3])
    F = np.concatenate([F1, F1 + 8, [[16, 17, 18]], F1[:1]])
    mesh = Mesh(V.astype(np.float32), F.astype(np.int64), name="soup")
    rig = make_rig(mesh, tiny_config(rig__time_budget_s=60.0).rig)
    rig.validate(mesh.n_vertices)
    assert np.isfinite(rig.skin_weight).all()


def test_over_threshold_mesh_is_decimated_with_notice(demo):
    """A mesh over rig.max_faces is skinned on a decimated proxy and the pipeline says so."""
    from animamimic_addon import pipeline

    mesh, fr, cam = demo
    cfg = tiny_config(rig__max_faces=500, stage1__iterations=1, stage1__pre_iterations=0)
    res = pipeline.run_pipeline(mesh, Frames(fr.images[:2], fr.fps, fr.paths[:2]), cfg, camera=cam,
                                stage2_policy="never")
    assert res.rig.meta["proxy_vertices"] < mesh.n_vertices
    assert any("decimated" in w for w in res.warnings), res.warnings
    assert np.isfinite(res.motion.rotations).all()


def test_nan_skin_weights_in_given_rig(demo, demo_rig):
    from animamimic_addon import pipeline

    mesh, fr, cam = demo
    w = demo_rig.skin_weight.copy()
    w[3, 0] = np.nan
    bad = Rig(demo_rig.names, demo_rig.parents, demo_rig.rest, demo_rig.skin_index, w, demo_rig.tails)
    expect_input_error(pipeline.run_pipeline, mesh, fr, tiny_config(), camera=cam, rig=bad, names="rig",
                       pattern="finite")


def test_nan_skin_weights_in_gltf(tmp_path):
    """NaN JOINTS/WEIGHTS data in a skinned glTF: an error naming the file, or cleaned weights + warning."""
    j, bn = split_glb(GLB)
    prim = j["meshes"][0]["primitives"][0]
    if "WEIGHTS_0" not in prim["attributes"]:
        pytest.skip("demo mesh is not skinned")
    acc = j["accessors"][prim["attributes"]["WEIGHTS_0"]]
    view = j["bufferViews"][acc["bufferView"]]
    assert acc.get("componentType") == 5126
    bn = bytearray(bn)
    off = view.get("byteOffset", 0) + acc.get("byteOffset", 0)
    bn[off:off + 8] = np.array([np.nan, np.nan], np.float32).tobytes()
    p = tmp_path / "nanw.glb"
    p.write_bytes(join_glb(j, bytes(bn)))
    try:
        asset = gltf.load_asset(str(p))
    except InputError as e:
        assert str(p) in one_line(str(e))
    else:
        assert asset.rig is not None and np.isfinite(asset.rig.dense_weights(asset.mesh.n_vertices)).all()
        assert asset.warnings


def test_unirig_npz_pickle_refused(tmp_path, demo):
    """A UniRig npz whose object array would run code is refused; plain object arrays still load."""
    from animamimic_addon.rig.importers import rig_from_unirig

    mesh = demo[0]
    lo, hi = mesh.vertices.min(0), mesh.vertices.max(0)
    joints = np.stack([lo + (hi - lo) * [0.5, 0.5, f] for f in (0.3, 0.6, 0.9)])
    ok = tmp_path / "ok.npz"
    np.savez(ok, joints=joints, parents=np.array([None, 0, 1], dtype=object),
             names=np.array(["a", "b", "c"], dtype=object))
    rig = rig_from_unirig(ok, mesh)
    assert rig.n_joints == 3

    class Evil:
        def __reduce__(self):
            return (print, ("owned",))

    marker = tmp_path / "evil.npz"
    arr = np.empty(3, dtype=object)
    arr[:] = [None, 0, Evil()]
    np.savez(marker, joints=joints, parents=arr)
    expect_input_error(rig_from_unirig, marker, mesh, names=marker, pattern="refused")


# ----------------------------------------------------------------------------- frames

def test_frames_missing(tmp_path):
    expect_input_error(frames_io.load_frames, str(tmp_path / "nope"), names=tmp_path / "nope")


def test_frames_empty_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("hi")
    expect_input_error(frames_io.load_frames, str(tmp_path), names=tmp_path)


def test_frames_unreadable_file(tmp_path):
    for i in range(3):
        write_png(tmp_path / f"f{i}.png", np.full((16, 16, 3), 0.5))
    (tmp_path / "f3.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    msg = expect_input_error(frames_io.load_frames, str(tmp_path), names=tmp_path)
    assert "f3.png" in msg


def test_frames_mixed_sizes(tmp_path):
    for i in range(3):
        write_png(tmp_path / f"f{i}.png", np.full((16, 16, 3), 0.5))
    write_png(tmp_path / "f3.png", np.full((20, 16, 3), 0.5))
    msg = expect_input_error(frames_io.load_frames, str(tmp_path), names=tmp_path, pattern="size")
    assert "f3.png" in msg


def test_single_frame_warns(tmp_path):
    write_png(tmp_path / "f0.png", np.full((16, 16, 3), 0.5))
    fr = frames_io.load_frames(str(tmp_path))
    assert fr.n_frames == 1 and any("1 frame" in w for w in fr.warnings)


def _pipeline_on(images, demo, **over):
    from animamimic_addon import pipeline

    mesh, fr, cam = demo
    cfg = tiny_config(stage1__iterations=2, stage1__pre_iterations=0, **over)
    return pipeline.run_pipeline(mesh, Frames(images.astype(np.float32), fr.fps, list(fr.paths)), cfg,
                                 camera=cam, stage2_policy="if_better" if cfg.stage2.enabled else "never")


def _handled(images, demo, word):
    try:
        res = _pipeline_on(images, demo)
    except InputError as e:
        one_line(str(e))
        return None
    assert any(word in w for w in res.warnings), res.warnings
    assert np.isfinite(res.motion.rotations).all() and np.isfinite(res.motion.translations).all()
    return res


def test_all_black_frames(demo):
    _handled(np.zeros_like(demo[1].images), demo, "black")


def test_object_absent_from_frames(demo):
    imgs = demo[1].images.copy()
    imgs[1:] = imgs[0, :2, :2].mean((0, 1))  # frames 1.. are pure background
    _handled(imgs, demo, "no object")


def test_single_frame_pipeline(demo):
    """1 frame: warned, stage 1 runs, stage 2 (auto) is skipped with a notice instead of failing late."""
    res = _pipeline_on(demo[1].images[:1], demo, stage2__enabled=True)
    assert any("1 frame" in w for w in res.warnings)
    assert any("stage 2 skipped" in w for w in res.warnings), res.warnings
    assert res.vertex_motion is None
    assert res.motion.n_frames == 1 and np.isfinite(res.motion.rotations).all()


# ----------------------------------------------------------------------------- config

def test_config_unknown_key_names_closest():
    msg = expect_input_error(cfgmod.from_dict, {"stage1": {"iteratons": 5}}, pattern="did you mean 'iterations'")
    assert "stage1.iteratons" in msg


def test_config_unknown_section_names_closest():
    expect_input_error(cfgmod.from_dict, {"stage_1": {"iterations": 5}}, pattern="did you mean 'stage1'")


def test_config_removed_key_says_what_replaced_it():
    expect_input_error(cfgmod.from_dict, {"perceive": {"max_size": 320}}, names="perceive.max_size",
                       pattern="render.resolution")
    expect_input_error(cfgmod.with_settings, cfgmod.Config(), ["perceive.max_size=320"], names="perceive.max_size")


def test_config_wrong_type():
    expect_input_error(cfgmod.from_dict, {"render": {"resolution": "big"}}, names="render.resolution")


def test_config_bad_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[stage1\niterations = 3\n")
    expect_input_error(cfgmod.load_toml, str(p), names=p, pattern="TOML")


def test_config_bad_device(demo):
    from animamimic_addon.device import resolve_device

    expect_input_error(resolve_device, "tpu", names="tpu")
