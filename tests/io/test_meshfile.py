"""io.meshfile: glTF/OBJ/PLY/STL into records.Mesh (Z-up as stored, or up='Y'), appearance, errors."""

import cv2
import numpy as np
import pytest
import trimesh

from animamimic_addon.errors import InputError
from animamimic_addon.io import gltf, meshfile


def test_glb_via_load_asset(assets_dir):
    m = meshfile.load_mesh(str(assets_dir / "khronos_RiggedSimple.glb"))
    ref = gltf.load_asset(str(assets_dir / "khronos_RiggedSimple.glb")).mesh
    assert np.array_equal(m.vertices, ref.vertices) and np.array_equal(m.faces, ref.faces)


def test_ply_vertex_colours_and_scene_graph(tmp_path):
    box = trimesh.creation.box(extents=[1, 2, 3])
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(box.vertices), 1))
    box.export(tmp_path / "box.ply")
    m = meshfile.load_mesh(tmp_path / "box.ply")
    assert m.n_vertices == 8 and m.n_faces == 12
    assert np.allclose(m.bbox()[1] - m.bbox()[0], [1, 2, 3])  # Z-up as stored: no rotation
    assert m.color[0, 0] == pytest.approx([1, 0, 0])
    assert m.part_ids.max() == 0 and np.allclose(np.linalg.norm(m.normals, axis=1), 1)
    y = meshfile.load_mesh(tmp_path / "box.ply", up="Y")
    assert np.allclose(y.bbox()[1] - y.bbox()[0], [1, 3, 2])  # +Y up -> +Z up
    # a scene with a transformed node: transform applied
    sc = trimesh.Scene()
    sc.add_geometry(trimesh.creation.box(), transform=trimesh.transformations.translation_matrix([0, 0, 5]))
    sc.add_geometry(trimesh.creation.icosphere(subdivisions=1))
    sc.export(tmp_path / "scene.glb")
    s = meshfile.load_mesh(tmp_path / "scene.glb")
    assert s.part_ids.max() == 1


def test_obj_with_texture(tmp_path):
    (tmp_path / "q.obj").write_text("mtllib q.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 3 0 0\nv 4 0 0\nv 3 1 0\n"
                                    "vt 0 0\nvt 1 0\nvt 1 1\nvt 0 1\nusemtl m\nf 1/1 2/2 3/3\nf 1/1 3/3 4/4\n"
                                    "usemtl plain\nf 5 6 7\n")
    (tmp_path / "q.mtl").write_text("newmtl m\nKd 1 1 1\nmap_Kd tex.png\nnewmtl plain\nKd 0 1 0\n")
    img = np.zeros((8, 16, 3), np.uint8)
    img[:4] = [0, 0, 255]  # BGR: top half red
    cv2.imwrite(str(tmp_path / "tex.png"), img)
    m = meshfile.load_mesh(tmp_path / "q.obj")
    assert m.texture is not None and m.texture[0, 0] == pytest.approx([1, 0, 0])
    assert m.uv.shape == (m.n_faces, 3, 2)
    H = m.texture.shape[0]
    # v-up UVs: the corner with v = 1 samples the top (red) row
    top = [k for k in range(3) if m.uv[0, k, 1] > 0.9]
    for k in top:
        assert m.texture[int((1 - m.uv[0, k, 1]) * H), 0] == pytest.approx([1, 0, 0])
    assert m.n_faces == 3


def test_obj_texture_outside_folder_refused(tmp_path):
    d = tmp_path / "m"
    d.mkdir()
    cv2.imwrite(str(tmp_path / "secret.png"), np.zeros((4, 4, 3), np.uint8))
    (d / "q.obj").write_text("mtllib q.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nvt 0 0\nvt 1 0\nvt 1 1\n"
                             "usemtl m\nf 1/1 2/2 3/3\n")
    (d / "q.mtl").write_text("newmtl m\nmap_Kd ../secret.png\n")
    with pytest.raises(InputError, match="leaves the file's folder"):  # refused, not skipped silently
        meshfile.load_mesh(d / "q.obj")


def test_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        meshfile.load_mesh(tmp_path / "none.obj")
    (tmp_path / "a.xyz").write_text("1 2 3")
    with pytest.raises(InputError, match="unsupported"):
        meshfile.load_mesh(tmp_path / "a.xyz")
    (tmp_path / "pts.obj").write_text("v 0 0 0\nv 1 0 0\n")
    with pytest.raises(InputError, match="no triangle faces|cannot read"):
        meshfile.load_mesh(tmp_path / "pts.obj")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv nan 0 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(InputError, match="NaN"):
        meshfile.load_mesh(tmp_path / "nan.obj")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 99999\n")
    with pytest.raises(InputError) as ei:
        meshfile.load_mesh(tmp_path / "bad.ply")
    assert str(tmp_path / "bad.ply") in str(ei.value) and "\n" not in str(ei.value)
    with pytest.raises(InputError, match="up"):
        meshfile.load_mesh(tmp_path / "nan.obj", up="X")
