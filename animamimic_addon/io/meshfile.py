"""Static meshes from disk: ``load_mesh(path) -> records.Mesh``.

* ``.glb`` / ``.gltf``: ``gltf.load_asset(path).mesh`` (bind pose, glTF +Y up converted to +Z up).
* ``.obj`` / ``.ply`` / ``.stl`` / ``.off``: trimesh, scene graph applied.  **Axes: these files are
  taken as already Z-up (Blender's world) and are not rotated** (trimesh loads them as stored).
  Blender's own OBJ importer assumes Y-up by default; for such files pass ``up="Y"``, which
  applies the same +Y -> +Z map as the glTF reader.
* Appearance: vertex/face colours (display sRGB as stored) or material colour become per-corner
  ``color``; a texture (the one covering most faces) becomes ``texture`` with per-corner ``uv``
  (OBJ/PLY UVs are already v-up, texture row 0 = top).  Faces without that texture point at a
  white strip appended to it when the UVs allow (as in the glTF reader).
* Material/texture files named by the mesh must lie in the mesh's folder: any reference that is
  absolute, escapes it (``..``, symlinks) or is not a regular file is refused (io/confine.py).
  Errors are one-line errors.InputError naming the file.
"""
from __future__ import annotations

import os
from typing import Optional

import numpy as np

from ..errors import InputError
from ..records import Mesh
from . import confine, gltf

__all__ = ["load_mesh", "MESH_EXTS"]

MESH_EXTS = (".glb", ".gltf", ".obj", ".ply", ".stl", ".off")


def load_mesh(path, up: str = "Z") -> Mesh:
    """Load a static triangle mesh (world: metres, +Z up) from glTF/OBJ/PLY/STL/OFF."""
    path = os.fspath(path)
    if up not in ("Z", "Y"):
        raise InputError("up", f"must be 'Z' or 'Y', got {up!r}")
    if not os.path.exists(path):
        raise InputError(path, "file not found")
    if os.path.isdir(path):
        raise InputError(path, "is a folder, expected a mesh file")
    ext = os.path.splitext(path)[1].lower()
    if ext in (".glb", ".gltf"):
        return gltf.load_asset(path).mesh
    if ext not in MESH_EXTS:
        raise InputError(path, f"unsupported mesh format {ext or '(none)'}; use one of {', '.join(MESH_EXTS)}")
    if os.path.getsize(path) > gltf.MAX_FILE_BYTES:
        raise InputError(path, f"file exceeds the {gltf.MAX_FILE_BYTES >> 20} MiB limit")
    confine.check_mesh_file(path)  # every mtllib / map_* / TextureFile inside the file's folder
    return _load_trimesh(path, up)


def _resolver(folder: str):
    import trimesh.resolvers as R

    class _Safe(R.FilePathResolver):
        def get(self, name):
            name = str(name).replace("\\", "/")
            full = os.path.realpath(os.path.join(folder, name))
            if os.path.isabs(name) or os.path.commonpath([full, folder]) != folder:
                raise FileNotFoundError(f"refusing {name!r} outside the mesh's folder")
            return super().get(name)

    return _Safe(os.path.join(folder, "_"))


def _load_trimesh(path: str, up: str) -> Mesh:
    import trimesh

    folder = os.path.dirname(os.path.realpath(path))
    try:
        scene = trimesh.load(path, force="scene", resolver=_resolver(folder), process=False)
    except Exception as e:  # noqa: BLE001 - any parser failure is bad input
        raise InputError(path, f"cannot read mesh ({type(e).__name__}: "
                               f"{str(e).splitlines()[0][:120] if str(e) else ''})") from None
    parts = []
    for node in scene.graph.nodes_geometry:
        T, gname = scene.graph[node]
        g = scene.geometry.get(gname)
        if g is None or not hasattr(g, "faces") or len(g.faces) == 0:
            continue
        parts.append((np.asarray(T, np.float64), g))
    if not parts:
        raise InputError(path, "contains no triangle faces")
    V_list, F_list, C_list, UV_list, tex_list = [], [], [], [], []
    maps = _mtl_maps(path, folder) if path.lower().endswith(".obj") else {}
    images: dict = {}
    off = 0
    for T, g in parts:
        v = np.asarray(g.vertices, np.float64)
        f = np.asarray(g.faces, np.int64).reshape(-1, 3)
        if f.size and (f.min() < 0 or f.max() >= len(v)):
            raise InputError(path, "face index out of range")
        v = v @ T[:3, :3].T + T[:3, 3]
        if np.linalg.det(T[:3, :3]) < 0:
            f = f[:, [0, 2, 1]]
        col, uv, tex = _appearance(g, f, maps, images)
        V_list.append(v)
        F_list.append(f + off)
        C_list.append(col)
        UV_list.append(uv)
        tex_list.append(tex)
        off += len(v)
    V = np.concatenate(V_list)
    F = np.concatenate(F_list)
    prim_of_face = np.concatenate([np.full(len(f), i) for i, f in enumerate(F_list)])
    good = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    F, prim_of_face = F[good], prim_of_face[good]
    color = np.concatenate(C_list)[good]
    if F.shape[0] == 0:
        raise InputError(path, "contains no non-degenerate faces")
    used = np.zeros(len(V), bool)
    used[F.reshape(-1)] = True
    if not np.all(np.isfinite(V[used])):
        raise InputError(path, f"{int((~np.isfinite(V[used]).all(1)).sum())} vertex position(s) are NaN/Inf")
    remap = np.cumsum(used) - 1
    Fk = remap[F]
    Vk = V[used]
    if not float(np.linalg.norm(Vk.max(0) - Vk.min(0))) > 0:
        raise InputError(path, "mesh has zero size (all vertices coincide)")
    area = np.linalg.norm(np.cross(Vk[Fk[:, 1]] - Vk[Fk[:, 0]], Vk[Fk[:, 2]] - Vk[Fk[:, 0]]), axis=1)
    if not (area > 0).any():
        raise InputError(path, "every face has zero area (all triangles are degenerate)")
    uv, texture = _merge_textures(F, prim_of_face, UV_list, tex_list,
                                  np.cumsum([0] + [len(v) for v in V_list]))
    if up == "Y":
        Vk = Vk @ gltf.GLTF_TO_BLENDER.T
    normals = gltf.vertex_normals(Vk, Fk)
    return Mesh(Vk, Fk, normals=normals, uv=uv, texture=texture, color=color,
                part_ids=gltf._part_ids(Vk, Fk), name=os.path.splitext(os.path.basename(path))[0])


def _rgba01(c) -> np.ndarray:
    c = np.asarray(c, np.float64)
    if c.size and c.max() > 1.0:
        c = c / 255.0
    return c


def _safe_join(folder: str, name: str) -> Optional[str]:
    name = name.strip().strip('"').replace("\\", "/")
    full = os.path.realpath(os.path.join(folder, name))
    if not name or os.path.isabs(name) or os.path.commonpath([full, folder]) != folder or not os.path.isfile(full):
        return None
    return full


def _mtl_maps(obj_path: str, folder: str) -> dict:
    """{material name: diffuse texture path} from the OBJ's mtllib files (files outside the folder refused)."""
    libs = []
    with open(obj_path, "r", errors="replace") as fh:
        for line in fh:
            if line.startswith("mtllib"):
                libs += [x for x in line.split()[1:]]
    out, cur = {}, None
    for lib in libs:
        p = _safe_join(folder, lib)
        if p is None:
            continue
        with open(p, "r", errors="replace") as fh:
            for line in fh:
                tok = line.split()
                if not tok:
                    continue
                if tok[0] == "newmtl" and len(tok) > 1:
                    cur = " ".join(tok[1:])
                elif tok[0].lower() == "map_kd" and cur is not None and len(tok) > 1:
                    t = _safe_join(os.path.dirname(p), tok[-1])
                    if t is not None:
                        out[cur] = t
    return out


def _read_texture(p: str, cache: dict) -> Optional[np.ndarray]:
    if p in cache:
        return cache[p]
    import cv2

    img = cv2.imread(p, cv2.IMREAD_COLOR)
    tex = None if img is None else cv2.cvtColor(img, cv2.COLOR_BGR2RGB).astype(np.float32) / 255.0
    cache[p] = tex
    return tex


def _appearance(g, f, maps: dict, images: dict):
    """Per-corner colour (F, 3, 3), per-vertex UV (V, 2) or None, texture image or None."""
    nf = len(f)
    col = np.ones((nf, 3, 3))
    uv = tex = None
    vis = getattr(g, "visual", None)
    kind = getattr(vis, "kind", None)
    if kind == "vertex":
        vc = _rgba01(vis.vertex_colors)[:, :3]
        if len(vc) == len(g.vertices):
            col = vc[f]
    elif kind == "face":
        fc = _rgba01(vis.face_colors)[:, :3]
        if len(fc) == nf:
            col = np.repeat(fc[:, None], 3, 1)
    elif kind == "texture":
        mat = getattr(vis, "material", None)
        base = None
        img = None
        if mat is not None:
            base = getattr(mat, "baseColorFactor", None)
            if base is None:
                base = getattr(mat, "main_color", None) if getattr(mat, "image", None) is None else None
            img = getattr(mat, "baseColorTexture", None) or getattr(mat, "image", None)
        if base is not None:
            col[:] = _rgba01(base)[:3]
        u = getattr(vis, "uv", None)
        if u is not None and len(u) == len(g.vertices):
            if img is not None:
                try:
                    tex = np.asarray(img.convert("RGB"), np.float32) / 255.0
                except Exception:  # noqa: BLE001 - an undecodable texture is dropped
                    tex = None
            elif getattr(mat, "name", None) in maps:
                tex = _read_texture(maps[mat.name], images)
                if tex is not None:
                    col[:] = 1.0  # OBJ: Kd multiplies the map in some tools, not in Blender's importer
            if tex is not None:
                uv = np.asarray(u, np.float64)[:, :2]
    return col, uv, tex


def _merge_textures(F, prim_of_face, UV_list, tex_list, v_offsets):
    """Per-corner UV (F, 3, 2) and one texture: the image covering most faces (or None, None)."""
    counts = {}
    for p, (u, t) in enumerate(zip(UV_list, tex_list)):
        if u is not None and t is not None:
            counts[p] = int((prim_of_face == p).sum())
    if not counts:
        return None, None
    best = max(counts, key=counts.get)
    tex = tex_list[best]
    same = [p for p in counts if tex_list[p] is tex or (tex_list[p].shape == tex.shape
                                                         and np.array_equal(tex_list[p], tex))]
    uvc = np.zeros(F.shape + (2,))
    for p in same:
        sel = prim_of_face == p
        uvc[sel] = UV_list[p][F[sel] - v_offsets[p]]
    textured = np.isin(prim_of_face, same)
    if not textured.all():
        tu = uvc[textured]
        if tu.size and tu.min() >= -1e-4 and tu.max() <= 1 + 1e-4:
            # white strip below the image (v-up: v = 0 is the bottom row) for untextured faces
            H, W = tex.shape[:2]
            strip = max(2, H // 64)
            tex = np.concatenate([tex, np.ones((strip, W, 3), np.float32)], 0)
            Hn = H + strip
            uvc[..., 1] = (uvc[..., 1] * H + strip) / Hn
            uvc[~textured] = np.array([0.5, strip * 0.5 / Hn])
    return uvc, tex
