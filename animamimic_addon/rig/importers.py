"""Rig data from files, mapped onto the selected mesh (weights transferred when vertex orders differ).

* ``rig_from_gltf(path, mesh)``: the skin of a rigged glTF/GLB (io.gltf.load_asset).
* ``rig_from_unirig(npz_path, mesh)``: UniRig's ``predict_skeleton.npz`` / ``predict_skin.npz`` /
  ``raw_data.npz`` (keys ``joints`` (J,3) heads, ``tails`` (J,3), ``parents`` (J,) with ``None``
  for the root, ``names`` (J,), optional ``skin`` (N,J) and ``vertices`` (N,3)).
* ``rig_from_rignet(txt_path, mesh)``: RigNet ``*_rig.txt`` lines ``joints name x y z``,
  ``root name``, ``hier parent child``, ``skin vid j w j w ...``.

Frame assumption (documented; UniRig/RigNet normalise meshes and are Y-up): the file's
coordinates are mapped onto the mesh by the best of a few candidate similarity transforms:
{as is, glTF Y-up -> Z-up} x {as is, the file's frame normalised to the mesh's bounding box}.
When the file carries its own vertices the candidate whose vertices lie closest to the mesh
(mean nearest-neighbour distance) wins; otherwise the one putting most joints inside the mesh
volume (winding number), ties going to "as is".  Missing skin weights are computed by bone heat.
"""
from __future__ import annotations

import pickle
import zipfile
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ..errors import InputError
from ..records import Mesh, Rig
from .config import RigConfig
from .skin import top_k, transfer

_YUP_TO_ZUP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # glTF (x, y, z) -> Blender (x, -z, y)


def _box(P: np.ndarray) -> tuple[np.ndarray, float]:
    lo, hi = P.min(0), P.max(0)
    return 0.5 * (lo + hi), float(np.ptp(P, axis=0).max()) or 1.0


def frame_candidates(src_pts: np.ndarray, mesh: Mesh) -> list:
    """[(name, f)] similarity maps from a file's frame to the mesh's world frame."""
    mc, ms = _box(mesh.vertices.astype(np.float64))
    out = []
    for rot_name, Rm in (("as-is", np.eye(3)), ("y-up", _YUP_TO_ZUP)):
        out.append((rot_name, lambda P, Rm=Rm: np.asarray(P, np.float64) @ Rm.T))
        Q = src_pts @ Rm.T
        c, s = _box(Q)
        out.append((rot_name + "+bbox", lambda P, Rm=Rm, c=c, s=s: ((np.asarray(P, np.float64) @ Rm.T) - c)
                    * (ms / s) + mc))
    return out


def align_to_mesh(joints: np.ndarray, mesh: Mesh, vertices: np.ndarray | None = None) -> tuple:
    """(map function, candidate name) taking file coordinates onto the mesh (see module docstring)."""
    M = mesh.vertices.astype(np.float64)
    ref = vertices if vertices is not None and len(vertices) else joints
    cands = frame_candidates(np.asarray(ref, np.float64), mesh)
    diag = mesh.diagonal() or 1.0
    if vertices is not None and len(vertices):
        tree = cKDTree(M)
        sub = vertices[np.linspace(0, len(vertices) - 1, min(len(vertices), 4000)).astype(int)]
        scores = [tree.query(f(sub))[0].mean() / diag for _, f in cands]
    else:
        import igl

        Vn = (M - M.mean(0)) / diag
        scores = []
        for _, f in cands:
            Q = (f(joints) - M.mean(0)) / diag
            w = np.abs(igl.fast_winding_number(Vn, mesh.faces.astype(np.int64), np.ascontiguousarray(Q)))
            scores.append(-(w > 0.5).mean() + 1e-3 * len(scores))  # prefer earlier candidates on ties
    k = int(np.argmin(scores))
    return cands[k][1], cands[k][0]


def topo_sort(parents: list) -> np.ndarray:
    """Order with every parent before its children (roots first); raises on cycles."""
    J = len(parents)
    if all(p is None or -1 <= p < j for j, p in enumerate(parents)):
        return np.arange(J, dtype=np.int64)  # already sorted: keep the file's order
    kids = [[] for _ in range(J)]
    roots = []
    for j, p in enumerate(parents):
        (roots if p is None or p < 0 else kids[p]).append(j)
    order = []
    stack = list(reversed(roots))
    while stack:
        j = stack.pop()
        order.append(j)
        stack.extend(reversed(kids[j]))
    if len(order) != J:
        raise ValueError("joint hierarchy has a cycle or an unreachable joint")
    return np.array(order, np.int64)


def assemble(names: list, parents: list, heads: np.ndarray, tails: np.ndarray | None, W: np.ndarray | None,
             mesh: Mesh, source: str, cfg: RigConfig | None = None, meta: dict | None = None) -> Rig:
    """A validated Rig from unordered joint data; W (N,J) on the mesh's vertices or None (bone heat)."""
    cfg = cfg or RigConfig()
    J = len(names)
    if J == 0:
        raise InputError(source, "contains no joints")
    order = topo_sort(parents)
    inv = np.empty(J, np.int64)
    inv[order] = np.arange(J)
    par = np.array([-1 if parents[j] is None or parents[j] < 0 else inv[parents[j]] for j in order], np.int64)
    names = [str(names[j]) for j in order]
    seen = {}
    for i, n in enumerate(names):  # unique names
        if n in seen:
            seen[n] += 1
            names[i] = f"{n}.{seen[n]:03d}"
        else:
            seen[n] = 0
    heads = np.asarray(heads, np.float64)[order]
    rest = np.tile(np.eye(4), (J, 1, 1))
    rest[:, :3, 3] = heads
    if tails is None:
        from .joints import _tails

        diag = mesh.diagonal() or 1.0
        tails = _tails(heads, par, np.full(J, 0.02 * diag), diag)
    else:
        tails = np.asarray(tails, np.float64)[order]
    rig = Rig(names=names, parents=par, rest=rest, skin_index=np.zeros((0, 4), np.int64),
              skin_weight=np.zeros((0, 4)), tails=tails, meta=dict(meta or {}, source=source))
    if W is None:
        from .heuristic import heat_skin

        rig = heat_skin(mesh, rig, cfg)
        rig.meta["weights"] = "bone heat (file has none)"
    else:
        W = np.nan_to_num(np.asarray(W, np.float64)[:, order], nan=0.0).clip(0, None)
        empty = W.sum(1) <= 1e-12
        if empty.any():  # vertices the file leaves unweighted take their nearest joint
            W[empty, np.argmin(np.linalg.norm(mesh.vertices[empty, None].astype(np.float64) - heads[None], axis=2),
                               1)] = 1
        idx, w = top_k(W / W.sum(1, keepdims=True), cfg.max_influences, 0.0)
        rig = Rig(names=rig.names, parents=rig.parents, rest=rig.rest, skin_index=idx, skin_weight=w,
                  tails=tails, meta=rig.meta)
    try:
        rig.validate(mesh.n_vertices)
    except ValueError as e:
        raise InputError(source, f"rig does not fit the mesh: {e}") from None
    return rig


def _map_weights(W: np.ndarray, src_vertices: np.ndarray | None, src_faces: np.ndarray | None, mesh: Mesh,
                 source: str) -> np.ndarray:
    """Weights on the mesh's vertices: as given when the orders agree, else closest-point transfer."""
    N = mesh.n_vertices
    if src_vertices is None:
        if W.shape[0] != N:
            raise InputError(source, f"skin covers {W.shape[0]} vertices but the mesh has {N} and the file "
                                     "stores no vertices to transfer from")
        return W
    if W.shape[0] != len(src_vertices):
        raise InputError(source, f"skin has {W.shape[0]} rows for {len(src_vertices)} vertices")
    if len(src_vertices) == N and np.abs(src_vertices - mesh.vertices).max() <= 1e-4 * (mesh.diagonal() or 1):
        return W
    if src_faces is not None and len(src_faces):
        return transfer(src_vertices, src_faces, W, mesh.vertices.astype(np.float64))
    return W[cKDTree(src_vertices).query(mesh.vertices.astype(np.float64))[1]]


def rig_from_gltf(path, mesh: Mesh, cfg: RigConfig | None = None) -> Rig:
    """The rig of a skinned glTF/GLB file, mapped onto ``mesh`` (closest-point weight transfer)."""
    from ..io import gltf

    asset = gltf.load_asset(path)
    src = str(path)
    if asset.rig is None:
        raise InputError(src, "has no skinned or animated mesh to take a rig from")
    r = asset.rig
    W = r.dense_weights(asset.mesh.n_vertices).astype(np.float64)
    W = _map_weights(W, asset.mesh.vertices.astype(np.float64), asset.mesh.faces, mesh, src)
    par = [int(p) for p in r.parents]
    rig = assemble(r.names, par, r.heads, r.tails, W, mesh, "file", cfg, dict(r.meta, path=src))
    rig.rest = r.rest.copy()  # keep the file's rest orientations (sorted input keeps its order)
    return rig


_NPZ_CLASSES = {(m, n) for m in ("numpy.core.multiarray", "numpy._core.multiarray") for n in ("_reconstruct", "scalar")}
_NPZ_CLASSES |= {("numpy", "ndarray"), ("numpy", "dtype")}


class _NumpyOnlyUnpickler(pickle.Unpickler):
    """Unpickles object arrays of plain values (str, int, None, numpy scalars); refuses any other class."""

    def find_class(self, module, name):
        if (module, name) in _NPZ_CLASSES:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"object array refers to {module}.{name}, not plain data; refused")


class _Npz(dict):
    @property
    def files(self):
        return list(self)


def _load_npz_safe(src) -> _Npz:
    """Arrays of an .npz; object arrays read with a numpy-only unpickler (no code from the file runs)."""
    out = _Npz()
    with zipfile.ZipFile(src) as zf:
        for member in zf.namelist():
            if not member.endswith(".npy"):
                continue
            with zf.open(member) as fh:
                version = np.lib.format.read_magic(fh)
                read_header = np.lib.format.read_array_header_1_0 if version == (1, 0) else \
                    np.lib.format.read_array_header_2_0
                shape, fortran, dtype = read_header(fh)
                if dtype.hasobject:
                    arr = np.asarray(_NumpyOnlyUnpickler(fh).load())
                else:
                    arr = np.frombuffer(fh.read(), dtype=dtype, count=int(np.prod(shape)))
                    arr = arr.reshape(shape, order="F" if fortran else "C").copy()
            out[member[:-4]] = arr
    return out


def rig_from_unirig(npz_path, mesh: Mesh, cfg: RigConfig | None = None) -> Rig:
    """A UniRig npz (skeleton or skin prediction, or raw_data) mapped onto ``mesh``."""
    src = str(npz_path)
    try:
        d = _load_npz_safe(src)  # UniRig stores parents/names as object arrays: never a full unpickle
    except (OSError, ValueError, zipfile.BadZipFile, pickle.UnpicklingError, EOFError) as e:
        raise InputError(src, f"cannot read UniRig npz ({e})") from None
    for k in ("joints", "parents"):
        if k not in d.files:
            raise InputError(src, f"UniRig npz has no {k!r} array (has {', '.join(d.files)})")
    joints = np.asarray(d["joints"], np.float64).reshape(-1, 3)
    J = len(joints)
    parents = [None if p is None or (isinstance(p, (int, np.integer)) and p < 0) else int(p)
               for p in list(d["parents"])]
    if len(parents) != J or any(p is not None and not 0 <= p < J for p in parents):
        raise InputError(src, "UniRig parents do not match its joints")
    names = [str(n) for n in d["names"]] if "names" in d.files else [f"bone_{i}" for i in range(J)]
    tails = np.asarray(d["tails"], np.float64).reshape(-1, 3) if "tails" in d.files else None
    verts = np.asarray(d["vertices"], np.float64).reshape(-1, 3) if "vertices" in d.files else None
    faces = np.asarray(d["faces"], np.int64).reshape(-1, 3) if "faces" in d.files else None
    f, how = align_to_mesh(joints, mesh, verts)
    heads = f(joints)
    tails = None if tails is None else f(tails)
    W = None
    if "skin" in d.files and d["skin"].size:
        W = np.asarray(d["skin"], np.float64)
        if W.ndim != 2 or W.shape[1] != J:
            raise InputError(src, f"UniRig skin has shape {W.shape}, expected (vertices, {J})")
        W = _map_weights(W, None if verts is None else f(verts), faces, mesh, src)
    return assemble(names, parents, heads, tails, W, mesh, "unirig", cfg, {"path": src, "frame": how})


def rig_from_rignet(txt_path, mesh: Mesh, cfg: RigConfig | None = None) -> Rig:
    """A RigNet ``*_rig.txt`` mapped onto ``mesh`` (skin rows are vertex ids of the mesh's order)."""
    src = str(txt_path)
    try:
        lines = Path(src).read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as e:
        raise InputError(src, f"cannot read RigNet file ({e.strerror or e})") from None
    pos, hier, skin, root = {}, [], [], None
    for ln, line in enumerate(lines, 1):
        t = line.split()
        if not t:
            continue
        try:
            if t[0] in ("joints", "joint"):
                pos[t[1]] = [float(x) for x in t[2:5]]
            elif t[0] == "root":
                root = t[1]
            elif t[0] == "hier":
                hier.append((t[1], t[2]))
            elif t[0] == "skin":
                skin.append((int(t[1]), t[2::2], [float(x) for x in t[3::2]]))
        except (IndexError, ValueError):
            raise InputError(src, f"line {ln}: cannot parse {line.strip()[:60]!r}") from None
    if not pos:
        raise InputError(src, "RigNet file has no 'joints' lines")
    names = list(pos)
    ix = {n: i for i, n in enumerate(names)}
    parents = [None] * len(names)
    for p, c in hier:
        if p not in ix or c not in ix:
            raise InputError(src, f"hier line names an unknown joint ({p} -> {c})")
        parents[ix[c]] = ix[p]
    if root is not None and root in ix and parents[ix[root]] is not None:
        raise InputError(src, f"root joint {root!r} has a parent")
    roots = [i for i, p in enumerate(parents) if p is None]
    if len(roots) > 1 and root in ix:  # keep one tree: attach strays to the declared root
        parents = [ix[root] if (p is None and i != ix[root]) else p for i, p in enumerate(parents)]
    joints = np.array([pos[n] for n in names], np.float64)
    f, how = align_to_mesh(joints, mesh, None)
    W = None
    if skin:
        W = np.zeros((mesh.n_vertices, len(names)))
        for vid, js, ws in skin:
            if not 0 <= vid < mesh.n_vertices:
                raise InputError(src, f"skin line for vertex {vid} but the mesh has {mesh.n_vertices} vertices")
            for jn, w in zip(js, ws):
                if jn not in ix:
                    raise InputError(src, f"skin line for vertex {vid} names unknown joint {jn!r}")
                W[vid, ix[jn]] += w
    return assemble(names, parents, f(joints), None, W, mesh, "rignet", cfg, {"path": src, "frame": how})
