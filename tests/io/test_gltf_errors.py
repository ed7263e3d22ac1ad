"""Bad glTF input: every case is a one-line errors.InputError naming the file (never a crash/hang)."""
import base64
import json
import os
import struct
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(__file__))
from io_builder import Builder, join_glb, split_glb  # noqa: E402

from animamimic_addon.errors import InputError  # noqa: E402
from animamimic_addon.io import gltf  # noqa: E402

SMALL = "khronos_RiggedSimple.glb"


@pytest.fixture
def glb_bytes(assets_dir):
    return (assets_dir / SMALL).read_bytes()


def _expect(path, pattern):
    with pytest.raises(InputError) as ei:
        gltf.load_asset(str(path))
    msg = str(ei.value)
    assert "\n" not in msg
    assert str(path) in msg
    assert pattern.lower() in msg.lower(), msg
    return msg


def _as_gltf(tmp_path, glb, name="a.gltf", bin_name="a.bin", mutate=None):
    j, bn = split_glb(glb)
    (tmp_path / bin_name).write_bytes(bn)
    j["buffers"][0]["uri"] = bin_name
    if mutate:
        mutate(j)
    p = tmp_path / name
    p.write_text(json.dumps(j))
    return p


def test_truncated_glb(tmp_path, glb_bytes):
    for cut in (10, 100, len(glb_bytes) // 2, len(glb_bytes) - 1):
        p = tmp_path / f"cut{cut}.glb"
        p.write_bytes(glb_bytes[:cut])
        _expect(p, "truncated")


def test_wrong_magic(tmp_path, glb_bytes):
    p = tmp_path / "magic.glb"
    p.write_bytes(b"glTX" + glb_bytes[4:])
    _expect(p, "not a GLB")
    p = tmp_path / "ver.glb"
    p.write_bytes(glb_bytes[:4] + struct.pack("<I", 1) + glb_bytes[8:])
    _expect(p, "version")


def test_bad_json(tmp_path, glb_bytes):
    n = struct.unpack_from("<I", glb_bytes, 12)[0]
    bad = glb_bytes[:20] + b"{" * n + glb_bytes[20 + n:]
    p = tmp_path / "json.glb"
    p.write_bytes(bad)
    _expect(p, "bad JSON")
    q = tmp_path / "json.gltf"
    q.write_text('{"asset": {"version": "2.0"}, "meshes": [')
    _expect(q, "bad JSON")
    r = tmp_path / "list.gltf"
    r.write_text("[1, 2]")
    _expect(r, "bad JSON")


@pytest.mark.parametrize("uri,pattern", [
    ("/etc/passwd", "absolute"),
    ("../outside.bin", "leaves the file's folder"),
    ("sub/../../outside.bin", "leaves the file's folder"),
    ("%2E%2E/outside.bin", "leaves the file's folder"),
    ("file:///etc/passwd", "refusing URI"),
    ("http://example.com/a.bin", "refusing URI"),
    ("C:/Windows/a.bin", "absolute"),
    ("missing.bin", "not found"),
])
def test_buffer_uri_refused(tmp_path, glb_bytes, uri, pattern):
    (tmp_path.parent / "outside.bin").write_bytes(split_glb(glb_bytes)[1])
    p = _as_gltf(tmp_path, glb_bytes, mutate=lambda j: j["buffers"][0].__setitem__("uri", uri))
    _expect(p, pattern)


def test_symlink_escape_refused(tmp_path, glb_bytes):
    outside = tmp_path.parent / "outside_link_target.bin"
    outside.write_bytes(split_glb(glb_bytes)[1])
    os.symlink(outside, tmp_path / "link.bin")
    p = _as_gltf(tmp_path, glb_bytes, bin_name="a.bin", mutate=lambda j: j["buffers"][0].__setitem__("uri", "link.bin"))
    _expect(p, "leaves the file's folder")


def test_image_uri_refused(tmp_path):
    b = Builder()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    b.j["images"] = [{"uri": "../secret.png"}]
    b.j["textures"] = [{"source": 0}]
    b.j["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
    uv = b.accessor(np.zeros((3, 2), np.float32))
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 2]], material=0, extra={"TEXCOORD_0": uv}))
    p = b.write_glb(tmp_path / "img.glb")
    _expect(p, "leaves the file's folder")


def test_data_uri_too_large(tmp_path, glb_bytes, monkeypatch):
    j, bn = split_glb(glb_bytes)
    j["buffers"][0]["uri"] = "data:application/octet-stream;base64," + base64.b64encode(bn).decode()
    p = tmp_path / "big.gltf"
    p.write_text(json.dumps(j))
    assert gltf.load_asset(str(p)).rig is not None  # fine under the real limit
    monkeypatch.setattr(gltf, "MAX_DATA_URI_BYTES", 1000)
    _expect(p, "exceeds")


def test_accessor_out_of_range(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    pos = j["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    j["accessors"][pos]["count"] = 10 ** 7
    p = tmp_path / "range.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "out of range")
    j, bn = split_glb(glb_bytes)
    j["bufferViews"][0]["byteLength"] = 10 ** 8
    p2 = tmp_path / "view.glb"
    p2.write_bytes(join_glb(j, bn))
    _expect(p2, "out of range")


def test_index_out_of_range(tmp_path):
    b = Builder()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 7]]))
    _expect(b.write_glb(tmp_path / "idx.glb"), "out of range")


def test_unknown_component_type(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    pos = j["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    j["accessors"][pos]["componentType"] = 9999
    p = tmp_path / "ct.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "componentType")


def test_no_meshes(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    j.pop("meshes")
    for n in j["nodes"]:
        n.pop("mesh", None)
        n.pop("skin", None)
    p = tmp_path / "nomesh.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "no meshes")


def test_zero_faces(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    ind = j["meshes"][0]["primitives"][0]["indices"]
    j["accessors"][ind]["count"] = 0
    p = tmp_path / "nofaces.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "0 faces")


def test_nan_positions(tmp_path):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [np.nan, 0, 0]], np.float32)
    b = Builder()
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 3]]))
    _expect(b.write_glb(tmp_path / "nan.glb"), "NaN")
    # an unused NaN vertex is dropped with a warning instead
    b = Builder()
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 2]]))
    a = gltf.load_asset(b.write_glb(tmp_path / "nan_unused.glb"))
    assert a.mesh.n_vertices == 3 and np.isfinite(a.mesh.vertices).all()
    assert any("NaN" in w for w in a.warnings)
    b = Builder()
    b.node(root=True, mesh=b.mesh(v[:3], [[0, 1, 2]]), translation=[float("inf"), 0, 0])
    p = tmp_path / "inf.glb"  # json.dumps writes Infinity, which Python's parser accepts
    p.write_bytes(b.glb())
    _expect(p, "non-finite")


def test_missing_and_folder(tmp_path):
    _expect(tmp_path / "nope.glb", "not found")
    with pytest.raises(InputError, match="folder"):
        gltf.load_asset(str(tmp_path))


def test_structural_garbage_is_input_error(tmp_path, glb_bytes):
    """Random structural damage: always InputError (or a load), never another exception."""
    rng = np.random.default_rng(0)
    j0, bn = split_glb(glb_bytes)
    keys = [("accessors", "count"), ("accessors", "bufferView"), ("bufferViews", "byteOffset"),
            ("nodes", "children"), ("meshes", "primitives"), ("skins", "joints"), ("animations", "samplers")]
    for k in range(40):
        j = json.loads(json.dumps(j0))
        top, key = keys[k % len(keys)]
        items = j.get(top) or []
        if not items:
            continue
        it = items[int(rng.integers(len(items)))]
        it[key] = [None, -1, 10 ** 9, "x", [], {}, 3.5][int(rng.integers(7))]
        p = tmp_path / f"g{k}.glb"
        p.write_bytes(join_glb(j, bn))
        try:
            gltf.load_asset(str(p))
        except InputError as e:
            assert "\n" not in str(e) and str(p) in str(e)


def test_cycle_and_two_parents(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    j["nodes"][4].setdefault("children", []).append(0)  # Bone.001 -> Z_UP root: a cycle
    p = tmp_path / "cycle.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "cycle")
    j, bn = split_glb(glb_bytes)
    j["nodes"][0]["children"].append(4)  # second parent
    p = tmp_path / "two.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "two parents")


def test_huge_sparse_only_accessor(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    pos = j["meshes"][0]["primitives"][0]["attributes"]["POSITION"]
    j["accessors"][pos].pop("bufferView")
    j["accessors"][pos]["count"] = 10 ** 10
    p = tmp_path / "huge.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "too large")


def test_draco_required(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    j["extensionsRequired"] = ["KHR_draco_mesh_compression"]
    p = tmp_path / "draco.glb"
    p.write_bytes(join_glb(j, bn))
    _expect(p, "draco")


@pytest.mark.parametrize("name", ["khronos_RiggedSimple.glb", "quaternius_Snake.glb"])
def test_binary_corruption_fuzz(tmp_path, assets_dir, name):
    """Random byte damage in the binary chunk: an InputError, or a finite, valid asset (never NaN)."""
    data = bytearray((assets_dir / name).read_bytes())
    n = struct.unpack_from("<I", data, 12)[0]
    bin_start = 20 + n + 8
    rng = np.random.default_rng(1)
    for k in range(12):
        d = bytearray(data)
        pos = rng.integers(bin_start, len(d), 40)
        d[pos[0]:pos[0]] = b""  # keep length
        for p_ in pos:
            d[p_] = int(rng.integers(256))
        p = tmp_path / f"fz{k}.glb"
        p.write_bytes(bytes(d))
        try:
            a = gltf.load_asset(str(p))
        except InputError as e:
            assert "\n" not in str(e) and str(p) in str(e)
            continue
        m = a.mesh
        assert np.isfinite(m.vertices).all() and np.isfinite(m.normals).all() and np.isfinite(m.color).all()
        if m.uv is not None:
            assert np.isfinite(m.uv).all()
        if a.rig is not None:
            a.rig.validate(m.n_vertices)
            assert np.isfinite(a.rig.rest).all()
            for c in a.clips[:2]:
                mo = gltf.sample_clip(a, c.name, 12.0)
                assert np.isfinite(mo.rotations).all() and np.isfinite(mo.translations).all()


def test_absurd_clip_length_and_coordinates(tmp_path, glb_bytes):
    j, bn = split_glb(glb_bytes)
    inp = j["animations"][0]["samplers"][0]["input"]
    bv = j["accessors"][inp]
    view = j["bufferViews"][bv["bufferView"]]
    start = view.get("byteOffset", 0) + bv.get("byteOffset", 0)
    n = bv["count"]
    times = np.frombuffer(bn, np.float32, n, start).copy()
    times[-1] = 1e30
    bn2 = bn[:start] + times.tobytes() + bn[start + 4 * n:]
    p = tmp_path / "long.glb"
    p.write_bytes(join_glb(j, bn2))
    a = gltf.load_asset(str(p))
    with pytest.raises(InputError, match="pass n_frames"):
        gltf.sample_clip(a, 0, 24.0)
    with pytest.raises(InputError, match="n_frames"):
        gltf.sample_clip(a, 0, 24.0, n_frames=10 ** 9)
    assert gltf.sample_clip(a, 0, 24.0, n_frames=3).n_frames == 3
    b = Builder()
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float32)
    b.node(root=True, mesh=b.mesh(v, [[0, 1, 2]]), scale=[1e12, 1e12, 1e12])
    _expect(b.write_glb(tmp_path / "huge.glb"), "sane limit")
