"""No file leaves its folder: every file a mesh names (glTF uris anywhere, OBJ mtllib and every MTL map
statement, PLY TextureFile) must be a regular file inside the mesh's folder, checked before any
importer (the engine's or Blender's) sees the mesh.  Refusals are one-line InputErrors (batch exit 2)."""
from __future__ import annotations

import json
import os

import numpy as np
import pytest
from robustness_kit import DEMO, have_bpy, join_glb, one_line, run_batch, split_glb, write_png
from robustness_kit import DEMO_GLB as GLB

from animamimic_addon.errors import InputError
from animamimic_addon.io import gltf, meshfile


@pytest.fixture()
def layout(tmp_path):
    """tmp/secret/secret.png (must never be read) and tmp/in/ (the mesh's folder)."""
    (tmp_path / "secret").mkdir()
    write_png(tmp_path / "secret" / "secret.png", np.ones((4, 4, 3)))
    d = tmp_path / "in"
    d.mkdir()
    write_png(d / "ok.png", np.full((4, 4, 3), 0.5))
    return d


def gltf_with(folder, mutate, glb=False):
    """The demo horse with its buffer next to it, JSON changed by mutate(j)."""
    j, bn = split_glb(GLB)
    if glb:
        mutate(j)
        p = folder / "m.glb"
        p.write_bytes(join_glb(j, bn))
        return p
    (folder / "m.bin").write_bytes(bn)
    j["buffers"][0]["uri"] = "m.bin"
    mutate(j)
    p = folder / "m.gltf"
    p.write_text(json.dumps(j))
    return p


def add_texture(j, uri, slot="normalTexture", ext=None):
    """An image with ``uri`` used by the first material's ``slot`` (or by a texture extension ``ext``)."""
    j.setdefault("images", []).append({"uri": uri})
    src = len(j["images"]) - 1
    tex = {"extensions": {ext: {"source": src}}} if ext else {"source": src}
    j.setdefault("textures", []).append(tex)
    ti = len(j["textures"]) - 1
    m = j["materials"][0]
    if slot == "metallicRoughnessTexture":
        m.setdefault("pbrMetallicRoughness", {})[slot] = {"index": ti}
    else:
        m[slot] = {"index": ti}


def _confine():
    from animamimic_addon.io import confine

    return confine


def refused(fn, *args, needle=""):
    with pytest.raises(InputError) as ei:
        fn(*args)
    msg = one_line(str(ei.value))
    assert needle in msg, msg
    return msg


ESCAPES = ["../secret/secret.png", "../../../../../../../../etc/passwd", "/etc/passwd", "file:///etc/passwd",
           "%2e%2e/secret/secret.png", "sub/../../secret/secret.png", "..\\secret\\secret.png",
           "http://example.com/x.png", "C:/Windows/win.ini"]


@pytest.mark.parametrize("slot", ["normalTexture", "emissiveTexture", "occlusionTexture",
                                  "metallicRoughnessTexture"])
@pytest.mark.parametrize("uri", ESCAPES)
def test_gltf_any_material_slot_refused(layout, slot, uri):
    p = gltf_with(layout, lambda j: add_texture(j, uri, slot))
    refused(gltf.load_asset, str(p), needle=str(p))
    refused(meshfile.load_mesh, str(p))
    refused(_confine().check_mesh_file, str(p))


@pytest.mark.parametrize("ext", ["KHR_texture_basisu", "EXT_texture_webp", "MSFT_texture_dds"])
def test_gltf_texture_extension_images_refused(layout, ext):
    p = gltf_with(layout, lambda j: add_texture(j, "../secret/secret.png", "normalTexture", ext))
    refused(gltf.load_asset, str(p), needle="secret")


def test_gltf_uri_nested_in_any_extension_refused(layout):
    def mutate(j):
        j["extensions"] = {"VENDOR_x": {"deep": [{"more": {"uri": "../secret/secret.png"}}]}}

    p = gltf_with(layout, mutate)
    msg = refused(gltf.load_asset, str(p), needle="extensions.VENDOR_x")
    assert "leaves the file's folder" in msg


def test_glb_image_uri_refused(layout):
    p = gltf_with(layout, lambda j: add_texture(j, "../secret/secret.png", "occlusionTexture"), glb=True)
    refused(gltf.load_asset, str(p), needle="secret")


def test_gltf_symlink_out_of_folder_refused(layout):
    os.symlink(layout.parent / "secret" / "secret.png", layout / "link.png")
    p = gltf_with(layout, lambda j: add_texture(j, "link.png"))
    refused(gltf.load_asset, str(p), needle="link.png")


@pytest.mark.parametrize("kind", ["folder", "fifo"])
def test_gltf_non_file_refused(layout, kind):
    t = layout / "thing.png"
    os.mkdir(t) if kind == "folder" else os.mkfifo(t)
    p = gltf_with(layout, lambda j: add_texture(j, "thing.png"))
    refused(gltf.load_asset, str(p), needle="not a regular file")


def test_gltf_inside_folder_still_loads(layout):
    (layout / "tex").mkdir()
    write_png(layout / "tex" / "n.png", np.ones((4, 4, 3)))
    p = gltf_with(layout, lambda j: (add_texture(j, "tex/n.png"), add_texture(j, "tex/../ok.png", "emissiveTexture"),
                                     add_texture(j, "missing.png", "occlusionTexture")))
    assert gltf.load_asset(str(p)).mesh.n_faces > 0


# ------------------------------------------------------------------------------------------- OBJ / MTL / PLY

TRI = ("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nvt 0 0\nvt 1 0\nvt 0 1\nusemtl m\n"
       "f 1/1 2/2 3/3\nf 1/1 2/2 4/3\nf 1/1 3/2 4/3\nf 2/1 3/2 4/3\n")


def obj_with(folder, mtl_lines, mtllib="m.mtl"):
    (folder / "m.mtl").write_text("newmtl m\nKd 1 1 1\n" + "".join(x + "\n" for x in mtl_lines))
    p = folder / "m.obj"
    p.write_text(f"mtllib {mtllib}\n" + TRI)
    return p


@pytest.mark.parametrize("stmt", ["map_Kd ../secret/secret.png", "map_Bump -bm 0.5 ../secret/secret.png",
                                  "bump /etc/passwd", "disp ../secret/secret.png", "norm ../secret/secret.png",
                                  "refl -type sphere ../secret/secret.png", "map_Ks -o 0 0 0 -s 1 1 1 /etc/passwd",
                                  "map_d ..\\secret\\secret.png", "map_Pr ../secret/secret.png",
                                  "decal ../secret/secret.png", "map_Ke my ../secret/secret.png"])
def test_obj_every_mtl_map_refused(layout, stmt):
    p = obj_with(layout, [stmt])
    refused(meshfile.load_mesh, str(p), needle=str(p))
    refused(_confine().check_mesh_file, str(p))


@pytest.mark.parametrize("lib", ["../secret/x.mtl", "/etc/passwd", "sub/../../secret/x.mtl"])
def test_obj_mtllib_outside_refused(layout, lib):
    (layout.parent / "secret" / "x.mtl").write_text("newmtl m\nmap_Kd secret.png\n")
    p = obj_with(layout, [], mtllib=lib)
    refused(meshfile.load_mesh, str(p), needle="mtllib")


def test_obj_inside_folder_still_loads(layout):
    p = obj_with(layout, ["map_Kd ok.png", "map_Bump -bm 1 ok.png", "map_Ks missing.png"])
    assert meshfile.load_mesh(str(p)).n_faces == 4


def test_ply_texturefile_outside_refused(layout):
    p = layout / "m.ply"
    p.write_text("ply\nformat ascii 1.0\ncomment TextureFile ../secret/secret.png\nelement vertex 3\n"
                 "property float x\nproperty float y\nproperty float z\nelement face 1\n"
                 "property list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    refused(meshfile.load_mesh, str(p), needle="TextureFile")


def test_fbx_mesh_refused(layout):
    p = layout / "m.fbx"
    p.write_bytes(b"Kaydara FBX Binary  \x00")
    refused(_confine().check_mesh_file, str(p), needle="FBX")


# ------------------------------------------------------------------------------------------- batch

@pytest.mark.skipif(not have_bpy(), reason="batch.py needs the bpy module")
@pytest.mark.parametrize("kind", ["gltf_normal", "obj_bump"])
def test_batch_refuses_before_blender_imports(layout, tmp_path, kind, tiny_toml):
    if kind == "gltf_normal":
        mesh = gltf_with(layout, lambda j: add_texture(j, "../../../../../../../../etc/passwd"))
    else:
        mesh = obj_with(layout, ["map_Kd ok.png", "bump ../secret/secret.png"])
    out = tmp_path / "out"
    r = run_batch("--mesh", mesh, "--frames", DEMO / "frames", "--config", tiny_toml, "--stage2", "off",
                  "--no-export", "--out", out)
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    one_line(r.stderr)
    assert not out.exists()
