"""glTF 2.0 reader (GLB and .gltf + external .bin/images) without Blender or pygltflib.

``load_asset(path)`` returns the asset in the engine's world (Blender's: metres, +Z up):

* **Axes**: glTF is +Y up; every point is mapped by ``p_b = C @ p_g`` with
  ``C = [[1,0,0],[0,0,-1],[0,1,0]]`` and every joint frame by ``G_b = C @ G_g``, so
  rest-local frames and Motion deltas are the same numbers as in glTF's own frame.
* **Mesh** = the bind pose, all triangle primitives of all mesh nodes of the default scene
  merged.  Skinned vertices at a pose are (spec) ``sum_j w_j N_j(t) IBM_j v`` (N_j = joint node
  world, the mesh node's own transform ignored).  The bind pose gives every joint the frame
  ``B_j = M @ inverse(IBM_j)`` so that the bind mesh is ``M v``: ``M`` is the common value of
  ``N_j @ IBM_j`` when the nodes' rest TRS is a bind pose (then ``B_j = N_j`` and the mesh is
  what a spec viewer shows unanimated: Khronos samples), otherwise (FBX2glTF files, whose rest
  TRS is some other pose) ``M`` = the mesh node's world matrix, i.e. the IBMs define the bind
  pose (a warning says so).  Posed vertices stay exactly the spec's either way.
  Unskinned meshes: their node's world matrix; below a joint or an animated node they are
  rigidly bound (weight 1) to the nearest such node (animated non-joint nodes become joints);
  static ones are bound to the first joint if nothing animates it, else to their own top-level
  node added as a never-animated joint (so they stay put).
  Dropped with a warning: faces with a repeated corner, vertices used by no face (also when
  their position is NaN/Inf).  NaN/Inf positions on vertices that faces use: InputError.
  Points/lines primitives are skipped with a warning.  Morph targets: the Mesh is the base shape;
  ``Asset.morphs`` names them (one per mesh node and target).
* **Appearance**: per-corner ``color`` = baseColorFactor * COLOR_0, converted from glTF's
  linear values to display sRGB (the same space as the base-colour texture and video
  frames); final albedo = ``color * texture(uv)``.  One base-colour texture: the one used by
  the most faces; faces of other materials point at a white strip appended below it (or,
  when the textured UVs leave [0, 1], keep UV (0,0) with a warning).  UVs are flipped to
  Blender's convention (v up); texture row 0 = top of the image.
* **Rig**: the skins' joints plus the extra joints above, topologically ordered (parents
  before children; a joint's parent is its nearest joint ancestor node); names = node names
  made unique; ``meta["nodes"]`` = the glTF node of each joint.  ``rest`` = rigid part of each
  joint's bind frame (scale removed by polar decomposition, ``B = rest @ S``); posed frames
  are taken as ``N_j(t) @ inverse(S)``, so a constant node scale (FBX2glTF's 100) is folded
  into the skinning exactly and Motion translations are in world units.
  ``Asset.vertex_source`` (V, 4) = (node, mesh, primitive, vertex) each mesh vertex came from.
  Weights: top 4 over all JOINTS_n/WEIGHTS_n sets, NaN/negative entries zeroed, rows with
  no weight copy their nearest valid vertex's weights, then renormalised (warnings say so).
* ``sample_clip`` evaluates the whole node hierarchy (nodes above the skeleton included,
  folded into the roots; non-joint nodes between joints folded into the child), LINEAR/STEP/
  CUBICSPLINE with quaternion slerp, times clamped to the clip's key range, and expresses it
  as records.Motion deltas ``inverse(rest_local) @ inverse(G_parent(t)) @ G_joint(t)``.  A clip
  spans [first key, last key] over its channels; frame k is at first key + start_s + k / fps.
  Animated scale that cannot be represented is dropped (rotation = polar part) with a warning;
  joint positions stay exact.  Motion carries joints only; ``sample_morph_weights`` gives the
  (T, K) morph weights and ``sample_vertices`` the full evaluation (morph deltas, then
  skinning, as glTF orders them) as records.VertexMotion.  Files whose clips only animate morph
  weights (no skin, no node motion) load with ``rig=None`` and their clips listed.
* Limits: files up to MAX_FILE_BYTES, data: URIs up to MAX_DATA_URI_BYTES decoded, textures
  down-scaled to MAX_TEXTURE_SIDE.  External URIs must be relative paths inside the file's
  folder (no absolute paths, no ``..`` escape, symlinks resolved, no URL schemes).
"""
from __future__ import annotations

import base64
import json
import math
import os
import re
import struct
import urllib.parse
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

import numpy as np

from ..errors import InputError
from ..kinematics import nearest_rotation, quaternion_to_matrix, slerp
from ..records import Mesh, Motion, Rig, VertexMotion
from . import confine, imagesize

__all__ = ["Asset", "ClipInfo", "load_asset", "sample_clip", "sample_vertices", "sample_morph_weights",
           "clip_motion_amount", "clip_index",
           "GLTF_TO_BLENDER", "MAX_DATA_URI_BYTES", "MAX_FILE_BYTES"]

GLTF_TO_BLENDER = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)
_C4 = np.eye(4)
_C4[:3, :3] = GLTF_TO_BLENDER

MAX_DATA_URI_BYTES = 256 << 20  # decoded size of one data: URI
MAX_FILE_BYTES = 2 << 30  # any single file (GLB, .gltf, .bin, image)
MAX_TEXTURE_SIDE = 8192
MAX_COORDINATE = 1e9  # |world coordinate| beyond this is damage, not a model
MAX_CLIP_FRAMES = 100_000  # samples of one clip

_GLB_MAGIC = b"glTF"
_CHUNK_JSON = 0x4E4F534A
_CHUNK_BIN = 0x004E4942
_COMPONENT = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT2": 4, "MAT3": 9, "MAT4": 16}
_UNSUPPORTED_REQUIRED = {"KHR_draco_mesh_compression", "EXT_meshopt_compression", "KHR_meshopt_compression",
                         "KHR_texture_basisu"}


@dataclass
class ClipInfo:
    """One animation clip: name, duration in seconds, number of node TRS channels it drives."""

    name: str
    duration_s: float
    n_channels: int


@dataclass
class _Channel:
    node: int
    path: str  # translation | rotation | scale
    times: np.ndarray  # (K,) float64
    values: np.ndarray  # (K, C) or (K, 3, C) for CUBICSPLINE (in-tangent, value, out-tangent)
    interp: str


@dataclass
class _Clip:
    name: str
    start: float
    end: float
    channels: list  # node TRS channels
    morph: list = field(default_factory=list)  # "weights" channels, values (K, n_targets)


@dataclass
class _Scene:
    """What sample_clip needs: static node TRS, hierarchy, joints and their bind frames (glTF space)."""

    parents: np.ndarray  # (N,) node parent, -1 for roots
    order: list  # node indices, parents first
    trs: list  # per node (t(3), q(4) xyzw, s(3)) or None when given as a matrix
    local: np.ndarray  # (N, 4, 4) static local matrices
    joint_nodes: list  # rig joint j -> node index
    rig_parents: np.ndarray  # (J,)
    bind_rigid: np.ndarray  # (J, 4, 4) rigid bind frames (glTF space)
    scale_inv: np.ndarray  # (J, 4, 4) inverse of the scale part removed from each bind frame
    clips: list  # of _Clip
    morph_nodes: dict = field(default_factory=dict)  # mesh node -> (first target, n targets, default weights)
    morph_deltas: Optional[np.ndarray] = None  # (K, V, 3) float32 position deltas in the bind (Blender world)


@dataclass
class Asset:
    """A loaded glTF: bind-pose mesh, rig (None when nothing is skinned or animated), clips."""

    mesh: Mesh
    rig: Optional[Rig]
    clips: list
    warnings: list
    source: str
    _scene: Optional[_Scene] = field(default=None, repr=False, compare=False)
    morphs: list = field(default_factory=list)  # morph target (shape key) names found (not applied)
    # provenance of every mesh vertex: (node, mesh, primitive, vertex index in that primitive)
    vertex_source: Optional[np.ndarray] = field(default=None, repr=False, compare=False)


# ----------------------------------------------------------------------------------------------
# small math
# ----------------------------------------------------------------------------------------------

def trs_matrix(t: np.ndarray, q: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(..., 3), (..., 4) glTF xyzw quaternions, (..., 3) -> (..., 4, 4) = T @ R @ S."""
    R = quaternion_to_matrix(np.asarray(q, np.float64)[..., [3, 0, 1, 2]])
    shape = R.shape[:-2]
    M = np.zeros(shape + (4, 4))
    M[..., :3, :3] = R * np.asarray(s, np.float64)[..., None, :]
    M[..., :3, 3] = t
    M[..., 3, 3] = 1
    return M


def rigid_inverse(M: np.ndarray) -> np.ndarray:
    """(..., 4, 4) inverse of a rigid (rotation + translation) transform."""
    R = np.swapaxes(M[..., :3, :3], -1, -2)
    out = np.zeros_like(M)
    out[..., :3, :3] = R
    out[..., :3, 3] = -(R @ M[..., :3, 3:4])[..., 0]
    out[..., 3, 3] = 1
    return out


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear [0, 1] colour -> display sRGB [0, 1]."""
    c = np.clip(c, 0, 1)
    return np.where(c <= 0.0031308, 12.92 * c, 1.055 * np.power(c, 1 / 2.4) - 0.055)


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """(V, 3), (F, 3) -> (V, 3) area-weighted unit vertex normals (zero-area -> +Z)."""
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v, dtype=np.float64)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    ln = np.linalg.norm(n, axis=1, keepdims=True)
    return np.where(ln > 1e-20, n / np.maximum(ln, 1e-30), np.array([0, 0, 1.0]))


# ----------------------------------------------------------------------------------------------
# container, buffers, accessors
# ----------------------------------------------------------------------------------------------

class _Reader:
    def __init__(self, path: str):
        self.path = str(path)
        self.name = self.path
        self.folder = os.path.dirname(os.path.realpath(self.path))
        self.warnings: list = []
        self._buffers: dict = {}
        self._accessors: dict = {}
        self.glb_bin: Optional[bytes] = None
        self.doc = self._read()
        confine.check_gltf_doc(self.doc, self.folder, self.name)  # every uri, not only the ones read here

    def fail(self, problem: str):
        raise InputError(self.name, problem)

    # -- file ------------------------------------------------------------------------------
    def _read(self) -> dict:
        p = self.path
        if not os.path.exists(p):
            self.fail("file not found")
        if os.path.isdir(p):
            self.fail("is a folder, expected a .glb or .gltf file")
        size = os.path.getsize(p)
        if size > MAX_FILE_BYTES:
            self.fail(f"file is {size / 2**20:.0f} MiB, larger than the {MAX_FILE_BYTES >> 20} MiB limit")
        with open(p, "rb") as fh:
            data = fh.read()
        if data[:4] == _GLB_MAGIC:
            return self._read_glb(data)
        if p.lower().endswith(".glb"):
            self.fail(f"not a GLB file (magic {data[:4]!r}, expected b'glTF')")
        return self._parse_json(data)

    def _parse_json(self, data: bytes) -> dict:
        try:
            doc = json.loads(data.decode("utf-8-sig"))
        except (UnicodeDecodeError, ValueError) as e:
            self.fail(f"bad JSON ({str(e).splitlines()[0][:120]})")
        if not isinstance(doc, dict):
            self.fail("bad JSON (top level is not an object)")
        ver = str((doc.get("asset") or {}).get("version", ""))
        if not ver:
            self.warnings.append("asset.version missing; reading as glTF 2.0")
        elif not ver.startswith("2"):
            self.fail(f"glTF version {ver} is not supported (only 2.x)")
        req = set(doc.get("extensionsRequired") or []) & _UNSUPPORTED_REQUIRED
        if req:
            self.fail(f"requires unsupported extension(s) {', '.join(sorted(req))}; "
                      "decompress it first (e.g. gltf-transform copy)")
        return doc

    def _read_glb(self, data: bytes) -> dict:
        if len(data) < 20:
            self.fail(f"truncated GLB ({len(data)} bytes)")
        _, version, length = struct.unpack_from("<4sII", data, 0)
        if version != 2:
            self.fail(f"GLB version {version} is not supported (only 2)")
        if length > len(data):
            self.fail(f"truncated GLB (header says {length} bytes, file has {len(data)})")
        off, doc = 12, None
        while off + 8 <= length:
            clen, ctype = struct.unpack_from("<II", data, off)
            start, end = off + 8, off + 8 + clen
            if end > length:
                self.fail(f"truncated GLB (chunk at byte {off} needs {clen} bytes, {length - start} left)")
            if doc is None:
                if ctype != _CHUNK_JSON:
                    self.fail("GLB's first chunk is not JSON")
                doc = self._parse_json(data[start:end])
            elif ctype == _CHUNK_BIN and self.glb_bin is None:
                self.glb_bin = data[start:end]
            off = (end + 3) & ~3  # chunks are 4-byte aligned
        if doc is None:
            self.fail("GLB has no JSON chunk")
        return doc

    # -- uris ------------------------------------------------------------------------------
    def _uri_bytes(self, uri: str, what: str) -> bytes:
        if not isinstance(uri, str):
            self.fail(f"{what}: uri is not a string")
        if uri.startswith("data:"):
            head, _, payload = uri.partition(",")
            if ";base64" not in head:
                if len(payload) > MAX_DATA_URI_BYTES:
                    self.fail(f"{what}: data URI exceeds the {MAX_DATA_URI_BYTES >> 20} MiB limit")
                return urllib.parse.unquote_to_bytes(payload)
            if len(payload) * 3 // 4 > MAX_DATA_URI_BYTES:
                self.fail(f"{what}: data URI of {len(payload) * 3 // 4 >> 20} MiB exceeds the "
                          f"{MAX_DATA_URI_BYTES >> 20} MiB limit")
            try:
                return base64.b64decode(payload, validate=False)
            except (ValueError, TypeError):
                self.fail(f"{what}: data URI is not valid base64")
        rel = urllib.parse.unquote(uri)
        if re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:", rel) and not re.match(r"^[A-Za-z]:[\\/]", rel):
            self.fail(f"{what}: refusing URI {uri!r} (only relative file paths and data: URIs)")
        if rel.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", rel) or os.path.isabs(rel):
            self.fail(f"{what}: refusing absolute path {uri!r}")
        full = os.path.realpath(os.path.join(self.folder, rel))
        if os.path.commonpath([full, self.folder]) != self.folder:
            self.fail(f"{what}: refusing path {uri!r} that leaves the file's folder")
        if not os.path.isfile(full):
            self.fail(f"{what}: file {rel!r} not found next to the glTF")
        if os.path.getsize(full) > MAX_FILE_BYTES:
            self.fail(f"{what}: file {rel!r} exceeds the {MAX_FILE_BYTES >> 20} MiB limit")
        with open(full, "rb") as fh:
            return fh.read()

    def buffer(self, i: int) -> bytes:
        if i in self._buffers:
            return self._buffers[i]
        bufs = self.doc.get("buffers") or []
        if not isinstance(i, int) or not 0 <= i < len(bufs):
            self.fail(f"buffer {i} does not exist")
        b = bufs[i]
        if "uri" in b:
            data = self._uri_bytes(b["uri"], f"buffer {i}")
        else:
            if i != 0 or self.glb_bin is None:
                self.fail(f"buffer {i} has no uri and there is no GLB binary chunk")
            data = self.glb_bin
        n = int(b.get("byteLength", len(data)))
        if n > len(data):
            self.fail(f"buffer {i} is truncated ({len(data)} bytes, byteLength says {n})")
        self._buffers[i] = data
        return data

    def buffer_view(self, i: int) -> tuple:
        views = self.doc.get("bufferViews") or []
        if not isinstance(i, int) or not 0 <= i < len(views):
            self.fail(f"bufferView {i} does not exist")
        v = views[i]
        data = self.buffer(v.get("buffer", -1))
        off, n = int(v.get("byteOffset", 0)), int(v.get("byteLength", -1))
        if off < 0 or n < 0 or off + n > len(data):
            self.fail(f"bufferView {i} (bytes {off}..{off + n}) is out of range of buffer "
                      f"{v.get('buffer')} ({len(data)} bytes)")
        return data, off, n, v.get("byteStride")

    def accessor(self, i: int) -> np.ndarray:
        """(count, ncomp) array (float32 for float/normalised, else int64); cached."""
        if i in self._accessors:
            return self._accessors[i]
        accs = self.doc.get("accessors") or []
        if not isinstance(i, int) or not 0 <= i < len(accs):
            self.fail(f"accessor {i} does not exist")
        a = accs[i]
        ct = a.get("componentType")
        if ct not in _COMPONENT:
            self.fail(f"accessor {i}: unknown componentType {ct!r}")
        typ = a.get("type")
        if typ not in _NCOMP:
            self.fail(f"accessor {i}: unknown type {typ!r}")
        count = a.get("count")
        if not isinstance(count, int) or count < 0:
            self.fail(f"accessor {i}: bad count {count!r}")
        dt = np.dtype(_COMPONENT[ct])
        nc = _NCOMP[typ]
        if count * nc * 8 > MAX_FILE_BYTES:
            self.fail(f"accessor {i}: count {count} is too large")
        if "bufferView" in a:
            out = self._read_elements(i, a, dt, typ, count)
        else:
            out = np.zeros((count, nc), dt)
        sp = a.get("sparse")
        if sp:
            n = int(sp.get("count", 0))
            if not 0 <= n <= count:
                self.fail(f"accessor {i}: sparse count {n} outside 0..{count}")
            ia, va = sp.get("indices", {}), sp.get("values", {})
            ict = ia.get("componentType")
            if ict not in (5121, 5123, 5125):
                self.fail(f"accessor {i}: bad sparse index componentType {ict!r}")
            idx = self._read_raw(i, ia.get("bufferView"), int(ia.get("byteOffset", 0)),
                                 np.dtype(_COMPONENT[ict]), 1, n).reshape(-1).astype(np.int64)
            vals = self._read_raw(i, va.get("bufferView"), int(va.get("byteOffset", 0)), dt, nc, n)
            if n and (idx.min() < 0 or idx.max() >= count):
                self.fail(f"accessor {i}: sparse index out of range")
            out = out.copy()
            out[idx] = vals
        if a.get("normalized") and ct != 5126:
            maxv = float(np.iinfo(dt).max)
            out = np.maximum(out.astype(np.float32) / maxv, -1.0)
        elif ct == 5126:
            out = out.astype(np.float32, copy=False)
        else:
            out = out.astype(np.int64)
        self._accessors[i] = out
        return out

    def _read_raw(self, i, view, extra_off, dt, nc, count, stride=None) -> np.ndarray:
        data, voff, vlen, vstride = self.buffer_view(view)
        esize = dt.itemsize * nc
        stride = int(stride or vstride or esize)
        if stride < esize:
            self.fail(f"accessor {i}: byteStride {stride} smaller than its element ({esize} bytes)")
        start = voff + int(extra_off)
        need = 0 if count == 0 else stride * (count - 1) + esize
        if extra_off < 0 or start + need > voff + vlen:
            self.fail(f"accessor {i} is out of range of bufferView {view} "
                      f"(needs {int(extra_off) + need} bytes, view has {vlen})")
        if count == 0:
            return np.zeros((0, nc), dt)
        if stride == esize:
            return np.frombuffer(data, dt, count * nc, start).reshape(count, nc)
        raw = np.frombuffer(data, np.uint8, need, start)
        rows = np.lib.stride_tricks.as_strided(raw, (count, esize), (stride, 1))
        return np.ascontiguousarray(rows).view(dt).reshape(count, nc)

    def _read_elements(self, i, a, dt, typ, count) -> np.ndarray:
        nc = _NCOMP[typ]
        off = int(a.get("byteOffset", 0))
        if typ in ("MAT2", "MAT3") and dt.itemsize < 4:  # columns padded to 4 bytes
            rows = 2 if typ == "MAT2" else 3
            col = (rows * dt.itemsize + 3) & ~3
            raw = self._read_raw(i, a["bufferView"], off, np.dtype(np.uint8), col * rows, count,
                                 self.doc["bufferViews"][a["bufferView"]].get("byteStride"))
            raw = raw.reshape(count, rows, col)[:, :, :rows * dt.itemsize]
            return np.ascontiguousarray(raw).view(dt).reshape(count, nc)
        return self._read_raw(i, a["bufferView"], off, dt, nc, count)

    def image_bytes(self, i: int) -> bytes:
        imgs = self.doc.get("images") or []
        if not 0 <= i < len(imgs):
            self.fail(f"image {i} does not exist")
        im = imgs[i]
        if "uri" in im:
            return self._uri_bytes(im["uri"], f"image {i}")
        if "bufferView" in im:
            data, off, n, _ = self.buffer_view(im["bufferView"])
            return bytes(data[off:off + n])
        self.fail(f"image {i} has neither uri nor bufferView")


# ----------------------------------------------------------------------------------------------
# nodes
# ----------------------------------------------------------------------------------------------

def _node_locals(r: _Reader):
    nodes = r.doc.get("nodes") or []
    N = len(nodes)
    local = np.zeros((N, 4, 4))
    trs = []
    for n, nd in enumerate(nodes):
        if "matrix" in nd:
            m = np.asarray(nd["matrix"], np.float64)
            if m.shape != (16,):
                r.fail(f"node {n}: matrix must have 16 numbers")
            local[n] = m.reshape(4, 4).T
            trs.append(None)
        else:
            t = np.asarray(nd.get("translation", [0, 0, 0]), np.float64)
            q = np.asarray(nd.get("rotation", [0, 0, 0, 1]), np.float64)
            s = np.asarray(nd.get("scale", [1, 1, 1]), np.float64)
            if t.shape != (3,) or q.shape != (4,) or s.shape != (3,):
                r.fail(f"node {n}: bad translation/rotation/scale")
            local[n] = trs_matrix(t, q, s)
            trs.append((t, q, s))
        if not np.all(np.isfinite(local[n])):
            r.fail(f"node {n} ({nd.get('name', '')!r}): non-finite transform")
    parents = np.full(N, -1, np.int64)
    for n, nd in enumerate(nodes):
        for c in nd.get("children") or []:
            if not isinstance(c, int) or not 0 <= c < N:
                r.fail(f"node {n}: child {c!r} does not exist")
            if parents[c] >= 0:
                r.fail(f"node {c} has two parents ({parents[c]} and {n})")
            parents[c] = n
    order, seen = [], np.zeros(N, bool)
    kids = [list(nd.get("children") or []) for nd in nodes]
    for root in [n for n in range(N) if parents[n] < 0]:
        stack = [root]
        while stack:
            n = stack.pop()
            seen[n] = True
            order.append(n)
            stack.extend(reversed(kids[n]))
    if not seen.all():
        r.fail("node hierarchy has a cycle")
    world = np.zeros_like(local)
    for n in order:
        world[n] = local[n] if parents[n] < 0 else world[parents[n]] @ local[n]
    return parents, order, trs, local, world


def _scene_nodes(r: _Reader, parents, order) -> list:
    scenes = r.doc.get("scenes") or []
    if scenes:
        si = r.doc.get("scene", 0)
        if not isinstance(si, int) or not 0 <= si < len(scenes):
            r.fail(f"default scene {si!r} does not exist")
        roots = set(scenes[si].get("nodes") or [])
        inscene, keep = set(), []
        for n in order:
            if n in roots or parents[n] in inscene:
                inscene.add(n)
                keep.append(n)
        return keep
    return list(order)


# ----------------------------------------------------------------------------------------------
# animation
# ----------------------------------------------------------------------------------------------

def _read_clips(r: _Reader, n_nodes: int, n_targets_of) -> list:
    """Animations -> _Clip list (TRS channels and morph-weight channels)."""
    clips, names = [], set()
    for ai, an in enumerate(r.doc.get("animations") or []):
        samplers = an.get("samplers") or []
        chans, morph, t0, t1 = [], [], math.inf, -math.inf
        for ch in an.get("channels") or []:
            tgt = ch.get("target") or {}
            node, path = tgt.get("node"), tgt.get("path")
            if path not in ("translation", "rotation", "scale", "weights") or not isinstance(node, int) \
                    or not 0 <= node < n_nodes:
                continue
            C = 4 if path == "rotation" else 3 if path != "weights" else n_targets_of(node)
            if C == 0:
                continue  # weights of a node without morph targets
            si = ch.get("sampler")
            if not isinstance(si, int) or not 0 <= si < len(samplers):
                r.fail(f"animation {ai}: channel sampler {si!r} does not exist")
            s = samplers[si]
            interp = s.get("interpolation", "LINEAR")
            if interp not in ("LINEAR", "STEP", "CUBICSPLINE"):
                r.fail(f"animation {ai}: unknown interpolation {interp!r}")
            times = r.accessor(s.get("input")).reshape(-1).astype(np.float64)
            vals = r.accessor(s.get("output")).astype(np.float64)
            K = times.shape[0]
            if K == 0:
                continue
            if path == "weights":
                vals = vals.reshape(-1, 1)
                per = 3 * C if interp == "CUBICSPLINE" else C
                if vals.shape[0] < K * per:
                    r.fail(f"animation {ai}: weights output has {vals.shape[0]} values, needs {K * per}")
                vals = vals[:K * per].reshape(K, 3, C) if interp == "CUBICSPLINE" else vals[:K * C].reshape(K, C)
            else:
                if vals.shape[1] != C:
                    r.fail(f"animation {ai}: {path} output has {vals.shape[1]} components, expected {C}")
                need = 3 * K if interp == "CUBICSPLINE" else K
                if vals.shape[0] < need:
                    r.fail(f"animation {ai}: sampler output has {vals.shape[0]} values, needs {need}")
                vals = vals[:need].reshape(K, 3, C) if interp == "CUBICSPLINE" else vals[:K]
            if not np.all(np.isfinite(times)) or not np.all(np.isfinite(vals)):
                r.fail(f"animation {ai}: non-finite keyframe times or values")
            if np.any(np.diff(times) < 0):
                r.fail(f"animation {ai}: keyframe times are not increasing")
            (morph if path == "weights" else chans).append(_Channel(node, path, times, vals, interp))
            t0, t1 = min(t0, times[0]), max(t1, times[-1])
        name = str(an.get("name") or f"clip{ai}")
        base, k = name, 1
        while name in names:
            name, k = f"{base}.{k:03d}", k + 1
        names.add(name)
        if not chans and not morph:
            t0 = t1 = 0.0
        clips.append(_Clip(name, float(t0), float(t1), chans, morph))
    return clips


def _sample_channel(ch: _Channel, t: np.ndarray) -> np.ndarray:
    """(T,) times -> (T, C) values of one channel."""
    times, K = ch.times, ch.times.shape[0]
    vals = ch.values[:, 1] if ch.interp == "CUBICSPLINE" else ch.values
    if K == 1:
        out = np.repeat(vals[:1], t.shape[0], 0)
    else:
        tc = np.clip(t, times[0], times[-1])
        i = np.clip(np.searchsorted(times, tc, side="right") - 1, 0, K - 2)
        dt = times[i + 1] - times[i]
        u = np.where(dt > 0, (tc - times[i]) / np.where(dt > 0, dt, 1), 0.0)
        if ch.interp == "STEP":
            out = np.where((u >= 1)[:, None], vals[i + 1], vals[i])
        elif ch.interp == "LINEAR":
            if ch.path == "rotation":
                out = slerp(vals[i], vals[i + 1], u)
            else:
                out = vals[i] + u[:, None] * (vals[i + 1] - vals[i])
        else:
            p0, p1 = vals[i], vals[i + 1]
            m0 = ch.values[i, 2] * dt[:, None]
            m1 = ch.values[i + 1, 0] * dt[:, None]
            u2, u3 = u * u, u * u * u
            out = ((2 * u3 - 3 * u2 + 1)[:, None] * p0 + (u3 - 2 * u2 + u)[:, None] * m0
                   + (-2 * u3 + 3 * u2)[:, None] * p1 + (u3 - u2)[:, None] * m1)
    if ch.path == "rotation":
        out = out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)
    return out


def _node_worlds(sc: _Scene, clip: Optional[_Clip], t: np.ndarray, needed: list) -> dict:
    """Node world matrices (T, 4, 4) at times t for the nodes in ``needed`` (parents first)."""
    T = t.shape[0]
    anim: dict = {}
    if clip is not None:
        for ch in clip.channels:
            anim.setdefault(ch.node, {})[ch.path] = _sample_channel(ch, t)
    world: dict = {}
    for n in needed:
        a = anim.get(n)
        if a and sc.trs[n] is not None:
            t0, q0, s0 = sc.trs[n]
            L = trs_matrix(a.get("translation", np.broadcast_to(t0, (T, 3))),
                           a.get("rotation", np.broadcast_to(q0, (T, 4))),
                           a.get("scale", np.broadcast_to(s0, (T, 3))))
        else:
            L = np.broadcast_to(sc.local[n], (T, 4, 4))
        p = sc.parents[n]
        world[n] = L if p < 0 else world[p] @ L
    return world


def _ancestors_first(sc: _Scene, nodes) -> list:
    need = set()
    for n in nodes:
        while n >= 0 and n not in need:
            need.add(n)
            n = int(sc.parents[n])
    return [n for n in sc.order if n in need]


def clip_index(asset: Asset, clip) -> int:
    """Index of a clip given by name or index (InputError when unknown)."""
    names = [c.name for c in asset.clips]
    if isinstance(clip, (int, np.integer)) and not isinstance(clip, bool):
        if 0 <= int(clip) < len(names):
            return int(clip)
    elif clip in names:
        return names.index(clip)
    raise InputError(asset.source, f"no clip {clip!r}; clips: {', '.join(names) or 'none'}")


def _clip_times(asset: Asset, clip, fps: float, n_frames: Optional[int], start_s: float, loop: bool = False):
    """(_Clip, (T,) sample times in seconds) for a clip given by name or index; ``loop``: times past the clip's end
    wrap around to its start (a cycle played again)."""
    if not fps or not math.isfinite(fps) or fps <= 0:
        raise InputError("fps", f"must be a positive number, got {fps!r}")
    if asset._scene is None:
        raise InputError(asset.source, "has no animation data")
    c = asset._scene.clips[clip_index(asset, clip)]
    if n_frames is None:
        span = max(0.0, c.end - c.start - float(start_s)) * fps
        if not span < MAX_CLIP_FRAMES:
            raise InputError(asset.source, f"clip {c.name!r} lasts {c.end - c.start:.4g} s, over "
                                           f"{MAX_CLIP_FRAMES} frames at {fps:g} fps; pass n_frames")
        n_frames = int(math.floor(span + 1e-6)) + 1
    n_frames = int(n_frames)
    if not 1 <= n_frames <= MAX_CLIP_FRAMES:
        raise InputError("n_frames", f"must be in 1..{MAX_CLIP_FRAMES}, got {n_frames}")
    t = float(start_s) + np.arange(n_frames) / float(fps)
    span = c.end - c.start
    if loop and span > 0:
        t = np.mod(t, span)
    return c, c.start + t


def sample_clip(asset: Asset, clip, fps: float, n_frames: Optional[int] = None, start_s: float = 0.0,
                loop: bool = False) -> Motion:
    """records.Motion of a clip (name or index) sampled at fps from start_s (seconds into the clip); ``loop``: frames
    past the clip's end play it again from its start (an in-place cycle repeated; root motion jumps back)."""
    if asset.rig is None or asset._scene is None:
        raise InputError(asset.source, "has no rig (nothing skinned or animated), so no clip to sample")
    c, t = _clip_times(asset, clip, fps, n_frames, start_s, loop)
    with np.errstate(all="ignore"):
        R, T, warn = _joint_deltas(asset._scene, c, t)
    if not (np.isfinite(R).all() and np.isfinite(T).all() and np.abs(T).max(initial=0) < MAX_COORDINATE):
        raise InputError(asset.source, f"clip {c.name!r}: joint motion is not finite (damaged keyframes)")
    for w in warn:
        if w not in asset.warnings:
            asset.warnings.append(w)
    return Motion(float(fps), R, T, names=list(asset.rig.names), name=c.name)


def sample_morph_weights(asset: Asset, clip, fps: float, n_frames: Optional[int] = None,
                         start_s: float = 0.0) -> np.ndarray:
    """(T, K) morph-target weights of a clip, K = len(asset.morphs); defaults where not animated."""
    c, t = _clip_times(asset, clip, fps, n_frames, start_s)
    sc = asset._scene
    K = len(asset.morphs)
    W = np.zeros((len(t), K), np.float32)
    for n, (k0, nt, dw) in sc.morph_nodes.items():
        W[:, k0:k0 + nt] = dw
    for ch in c.morph:
        if ch.node in sc.morph_nodes:
            k0, nt, _ = sc.morph_nodes[ch.node]
            W[:, k0:k0 + nt] = _sample_channel(ch, t)[:, :nt]
    return W


def sample_vertices(asset: Asset, clip, fps: float, n_frames: Optional[int] = None,
                    start_s: float = 0.0) -> VertexMotion:
    """records.VertexMotion of the whole mesh: morph targets first, then skinning (glTF order)."""
    c, t = _clip_times(asset, clip, fps, n_frames, start_s)
    sc = asset._scene
    base = np.broadcast_to(asset.mesh.vertices, (len(t),) + asset.mesh.vertices.shape)
    if sc.morph_deltas is not None and len(asset.morphs):
        W = sample_morph_weights(asset, clip, fps, len(t), start_s)
        base = base + np.einsum("tk,kvc->tvc", W, sc.morph_deltas)
    if asset.rig is None:
        return VertexMotion(float(fps), np.array(base, np.float32), name=c.name)
    A, warn = _joint_globals(sc, c, t)
    for w in warn:
        if w not in asset.warnings:
            asset.warnings.append(w)
    with np.errstate(all="ignore"):
        posed = _skin(asset.rig, _blender_skin_matrices(sc, A), base)
    if not np.isfinite(posed).all():
        raise InputError(asset.source, f"clip {c.name!r}: posed vertices are not finite (damaged keyframes)")
    return VertexMotion(float(fps), posed, name=c.name)


def _blender_skin_matrices(sc: _Scene, A: np.ndarray) -> np.ndarray:
    """(T, J, 3, 4) float32 skinning matrices in the Blender world from rigid joint frames A (glTF)."""
    return (_C4 @ A @ rigid_inverse(sc.bind_rigid) @ _C4.T)[..., :3, :].astype(np.float32)


def _skin(rig: Rig, M: np.ndarray, v: np.ndarray, sel: Optional[np.ndarray] = None) -> np.ndarray:
    """(T, V', 3) linear blend skinning of vertices v ((V', 3) or (T, V', 3)) with (T, J, 3, 4) matrices."""
    idx, w = rig.skin_index, rig.skin_weight
    if sel is not None:
        idx, w = idx[sel], w[sel]
    T = M.shape[0]
    v = np.broadcast_to(v, (T,) + v.shape[-2:]).astype(np.float32)
    posed = np.zeros(v.shape, np.float32)
    for k in range(idx.shape[1]):
        m = w[:, k] > 0
        if m.any():
            Mk = M[:, idx[m, k]]  # (T, v, 3, 4)
            posed[:, m] += w[m, k, None] * ((Mk[..., :3] @ v[:, m, :, None])[..., 0] + Mk[..., 3])
    return posed


def _joint_globals(sc: _Scene, c: Optional[_Clip], t: np.ndarray):
    """(T, J, 4, 4) rigid joint frames at times t (glTF space) and warnings."""
    needed = _ancestors_first(sc, sc.joint_nodes)
    W = _node_worlds(sc, c, t, needed)
    A = np.stack([W[n] for n in sc.joint_nodes], 1) @ sc.scale_inv  # rigid while scale is static
    warn = []
    dev = np.abs(np.swapaxes(A[..., :3, :3], -1, -2) @ A[..., :3, :3] - np.eye(3)).max(axis=(0, 2, 3))
    bad = np.nonzero(dev > 1e-3)[0]
    if bad.size:
        cname = c.name if c is not None else "rest"
        warn.append(f"clip {cname!r}: animated scale on {bad.size} joint(s) (e.g. joint {int(bad[0])}, "
                    f"max deviation {dev.max():.3g}) cannot be represented and was dropped")
        A = A.copy()
        A[..., :3, :3] = nearest_rotation(A[..., :3, :3])
    return A, warn


def _joint_deltas(sc: _Scene, c: Optional[_Clip], t: np.ndarray):
    """Per-joint rest-local deltas R (T, J, 3, 3), t (T, J, 3) and warnings."""
    A, warn = _joint_globals(sc, c, t)
    rest = sc.bind_rigid
    D = np.empty_like(A)
    for j in range(len(sc.joint_nodes)):
        p = int(sc.rig_parents[j])
        if p < 0:
            D[:, j] = rigid_inverse(rest[j]) @ A[:, j]
        else:
            rl = rigid_inverse(rest[p]) @ rest[j]
            D[:, j] = rigid_inverse(rl) @ (rigid_inverse(A[:, p]) @ A[:, j])
    Rm = D[..., :3, :3]
    if np.abs(np.swapaxes(Rm, -1, -2) @ Rm - np.eye(3)).max() > 1e-9:
        Rm = nearest_rotation(Rm)  # only round-off is left here: clean it
    return Rm.astype(np.float32), D[..., :3, 3].astype(np.float32), warn


MOTION_AMOUNT_MAX_VERTICES = 2000


def clip_motion_amount(asset: Asset, clip, fps: float, max_vertices: int = MOTION_AMOUNT_MAX_VERTICES) -> float:
    """Mean vertex displacement from the bind pose over the clip, as a fraction of the bbox diagonal.

    Evaluated in numpy on an evenly strided subset of at most ``max_vertices`` vertices.
    """
    if asset.rig is None or asset._scene is None:
        raise InputError(asset.source, "has no rig (nothing skinned or animated), so no clip to measure")
    sc = asset._scene
    c, t = _clip_times(asset, clip, fps, None, 0.0)
    A, _ = _joint_globals(sc, c, t)
    V = asset.mesh.n_vertices
    sel = np.arange(0, V, max(1, -(-V // max(1, max_vertices))))
    v = asset.mesh.vertices[sel]
    posed = _skin(asset.rig, _blender_skin_matrices(sc, A), v, sel)
    diag = max(asset.mesh.diagonal(), 1e-12)
    with np.errstate(all="ignore"):
        amount = float(np.linalg.norm(posed - v[None], axis=-1).mean() / diag)
    if not math.isfinite(amount):
        raise InputError(asset.source, f"clip {c.name!r}: joint motion is not finite (damaged keyframes)")
    return amount


# ----------------------------------------------------------------------------------------------
# mesh + rig assembly
# ----------------------------------------------------------------------------------------------

def _triangles(r: _Reader, prim: dict, n_verts: int, where: str) -> Optional[np.ndarray]:
    mode = prim.get("mode", 4)
    if "indices" in prim:
        idx = r.accessor(prim["indices"]).reshape(-1)
    else:
        idx = np.arange(n_verts, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= n_verts):
        r.fail(f"{where}: index {int(idx.max())} out of range of its {n_verts} vertices")
    if mode == 4:
        f = idx[: idx.size // 3 * 3].reshape(-1, 3)
    elif mode == 5:
        if idx.size < 3:
            return np.zeros((0, 3), np.int64)
        k = np.arange(idx.size - 2)
        f = np.stack([idx[k], idx[k + 1 + (k % 2)], idx[k + 2 - (k % 2)]], 1)
    elif mode == 6:
        if idx.size < 3:
            return np.zeros((0, 3), np.int64)
        k = np.arange(1, idx.size - 1)
        f = np.stack([np.full_like(k, idx[0]), idx[k], idx[k + 1]], 1)
    else:
        return None
    return f.astype(np.int64)


def _material_info(r: _Reader, mi) -> tuple:
    mats = r.doc.get("materials") or []
    if mi is None or not isinstance(mi, int) or not 0 <= mi < len(mats):
        return np.ones(4), None, 0, None
    m = mats[mi]
    pbr = m.get("pbrMetallicRoughness") or {}
    factor = np.asarray(pbr.get("baseColorFactor", [1, 1, 1, 1]), np.float64)
    tex = pbr.get("baseColorTexture")
    sg = (m.get("extensions") or {}).get("KHR_materials_pbrSpecularGlossiness")
    if sg:
        factor = np.asarray(sg.get("diffuseFactor", factor), np.float64)
        tex = sg.get("diffuseTexture", tex)
    if factor.shape != (4,) or not np.all(np.isfinite(factor)):
        factor = np.ones(4)
    if not tex:
        return factor, None, 0, None
    ti = tex.get("index")
    texs = r.doc.get("textures") or []
    if not isinstance(ti, int) or not 0 <= ti < len(texs):
        return factor, None, 0, None
    tx = texs[ti]
    src = tx.get("source")
    ext = tx.get("extensions") or {}
    for k in ("EXT_texture_webp", "KHR_texture_basisu", "MSFT_texture_dds"):
        if src is None and k in ext:
            src = ext[k].get("source")
    tt = (tex.get("extensions") or {}).get("KHR_texture_transform")
    tc = int(tt.get("texCoord", tex.get("texCoord", 0))) if isinstance(tt, dict) else int(tex.get("texCoord", 0))
    return factor, src, tc, tt


def _uv_transform(uv: np.ndarray, tt: Optional[dict]) -> np.ndarray:
    if not tt:
        return uv
    off = np.asarray(tt.get("offset", [0, 0]), np.float64)
    rot = float(tt.get("rotation", 0))
    sc = np.asarray(tt.get("scale", [1, 1]), np.float64)
    c, s = math.cos(rot), math.sin(rot)
    M = np.array([[c, s], [-s, c]]) @ np.diag(sc)
    return uv @ M.T + off


def image_size(data: bytes) -> Optional[tuple]:
    """(width, height) from an image header without decoding (PNG, JPEG, GIF, BMP, WebP, EXR), else None."""
    return imagesize.image_size(data)


def _decode_image(r: _Reader, src: int) -> Optional[np.ndarray]:
    """Base-colour image -> (H, W, 3) float32 RGB in [0, 1] (sRGB as stored), or None + warning."""
    import cv2

    data = r.image_bytes(src)
    flag = cv2.IMREAD_UNCHANGED
    wh = image_size(data)
    if wh is None:  # a decoder given a header it cannot size may allocate anything (decompression bomb)
        r.warnings.append(f"image {src}: could not decode ({len(data)} bytes, no readable size in its header); "
                          "texture ignored")
        return None
    if wh[0] * wh[1] > MAX_TEXTURE_SIDE ** 2:  # big: decoded reduced (JPEG) or whole and shrunk
        red = max(wh) / MAX_TEXTURE_SIDE
        flag = (cv2.IMREAD_REDUCED_COLOR_2 if red <= 2 else cv2.IMREAD_REDUCED_COLOR_4 if red <= 4
                else cv2.IMREAD_REDUCED_COLOR_8)
        if wh[0] * wh[1] > (64 if data[:2] == b"\xff\xd8" else 4) * MAX_TEXTURE_SIDE ** 2:
            r.warnings.append(f"image {src}: {wh[0]}x{wh[1]} is too large to decode; texture ignored")
            return None
    img = cv2.imdecode(np.frombuffer(data, np.uint8), flag)
    if img is None:
        r.warnings.append(f"image {src}: could not decode ({len(data)} bytes); texture ignored")
        return None
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 2:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., 0]), cv2.COLOR_GRAY2RGB)
    elif img.shape[2] == 4:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    else:
        img = cv2.cvtColor(np.ascontiguousarray(img[..., :3]), cv2.COLOR_BGR2RGB)
    if img.dtype == np.uint8:
        img = img.astype(np.float32) * np.float32(1 / 255)
    elif img.dtype == np.uint16:
        img = img.astype(np.float32) * np.float32(1 / 65535)
    else:
        img = np.clip(np.nan_to_num(img.astype(np.float32)), 0, 1)
    h, w = img.shape[:2]
    if max(h, w) > MAX_TEXTURE_SIDE or (wh is not None and max(wh) > MAX_TEXTURE_SIDE):
        s_ = MAX_TEXTURE_SIDE / max(h, w)
        if s_ < 1:
            img = cv2.resize(img, (max(1, int(w * s_)), max(1, int(h * s_))), interpolation=cv2.INTER_AREA)
        r.warnings.append(f"image {src}: {wh or (w, h)} texture downscaled to at most {MAX_TEXTURE_SIDE} px")
    return np.ascontiguousarray(img, dtype=np.float32)


def _weights_sets(r: _Reader, attrs: dict, n: int, where: str):
    """(n, 4k) joint indices and weights over all JOINTS_i/WEIGHTS_i sets."""
    js, ws, k = [], [], 0
    while f"JOINTS_{k}" in attrs and f"WEIGHTS_{k}" in attrs:
        j = r.accessor(attrs[f"JOINTS_{k}"])
        w = r.accessor(attrs[f"WEIGHTS_{k}"]).astype(np.float64)
        if j.shape != (n, 4) or w.shape != (n, 4):
            r.fail(f"{where}: JOINTS_{k}/WEIGHTS_{k} must be VEC4 with one per vertex")
        if j.dtype.kind == "f":
            j = np.nan_to_num(j).round().astype(np.int64)
        js.append(j)
        ws.append(w)
        k += 1
    if not js:
        return None, None
    return np.concatenate(js, 1), np.concatenate(ws, 1)


def load_asset(path) -> Asset:
    """Load a .glb/.gltf into an Asset (bind-pose Mesh, Rig or None, clips) in Blender's world."""
    path = str(path)
    r = _Reader(path)
    try:
        with np.errstate(all="ignore"):  # damaged floats (NaN/Inf, signalling NaNs) are checked explicitly
            return _build(r)
    except InputError:
        raise
    except (KeyError, IndexError, TypeError, ValueError, AttributeError, struct.error) as e:
        raise InputError(path, f"malformed glTF ({type(e).__name__}: {str(e)[:120]})") from None


def _skins(r: _Reader, mesh_nodes: list):
    """({mesh node: skin}, {skin: joint nodes}, {skin: (J, 4, 4) inverse bind matrices}) of the skinned meshes."""
    nodes, skins = r.doc.get("nodes") or [], r.doc.get("skins") or []
    skin_of = {}
    for n in mesh_nodes:
        s = nodes[n].get("skin")
        if s is not None:
            if not isinstance(s, int) or not 0 <= s < len(skins):
                r.fail(f"node {n}: skin {s!r} does not exist")
            skin_of[n] = s
    skin_joints, skin_ibm = {}, {}
    for si in sorted(set(skin_of.values())):
        sk = skins[si]
        jl = sk.get("joints") or []
        if not jl or any(not isinstance(j, int) or not 0 <= j < len(nodes) for j in jl):
            r.fail(f"skin {si}: joints missing or not nodes")
        if len(set(jl)) != len(jl):
            r.fail(f"skin {si}: a joint is listed twice")
        if "inverseBindMatrices" in sk:
            ibm = r.accessor(sk["inverseBindMatrices"]).astype(np.float64)
            if ibm.shape[1] != 16 or ibm.shape[0] < len(jl):
                r.fail(f"skin {si}: inverseBindMatrices must be MAT4 with one per joint")
            ibm = ibm[: len(jl)].reshape(-1, 4, 4).transpose(0, 2, 1)
            if not np.all(np.isfinite(ibm)) or np.any(np.abs(np.linalg.det(ibm[:, :3, :3])) < 1e-30):
                r.fail(f"skin {si}: inverseBindMatrices are not finite and invertible")
        else:
            ibm = np.broadcast_to(np.eye(4), (len(jl), 4, 4)).copy()  # spec default: identity
        skin_joints[si] = list(jl)
        skin_ibm[si] = ibm
    return skin_of, skin_joints, skin_ibm


def _bind_frames(r: _Reader, mesh_nodes: list, skin_of: dict, skin_joints: dict, skin_ibm: dict, world) -> dict:
    """{joint node: (4, 4) bind frame}.

    B_j = M @ inv(IBM_j): M = the common N_j @ IBM_j when the nodes' rest TRS is a bind pose (then B_j = N_j, and the
    bind mesh is what a spec viewer shows unanimated), otherwise M = the mesh node's world matrix (the IBMs alone
    define the bind pose).
    """
    bind_of_node: dict = {}
    conflict = False
    for n in mesh_nodes:
        if n not in skin_of:
            continue
        si = skin_of[n]
        jl, ibm = skin_joints[si], skin_ibm[si]
        Mj = world[jl] @ ibm
        scale = 1.0 + np.abs(Mj[0]).max()
        if np.abs(Mj - Mj[:1]).max() < 1e-3 * scale:
            M = Mj[0]
        else:
            M = world[n]
            r.warnings.append(f"skin {si}: the nodes' rest pose is not the bind pose; using the bind pose "
                              "of the inverse bind matrices (placed by the mesh node)")
        for k, jn in enumerate(jl):
            B = M @ np.linalg.inv(ibm[k])
            if jn in bind_of_node:
                if np.abs(bind_of_node[jn] - B).max() > 1e-4 * (1 + np.abs(B).max()):
                    conflict = True
            else:
                bind_of_node[jn] = B
    if conflict:
        r.warnings.append("skins disagree on a joint's bind frame; the first one is used")
    return bind_of_node


def _rigid_targets(r: _Reader, mesh_nodes: list, skin_of: dict, bind_of_node: dict, parents, order, animated: set,
                   world) -> dict:
    """{unskinned mesh node: the joint node it moves with rigidly}; nodes that become joints join ``bind_of_node``."""

    def under_animated(n):
        while n >= 0:
            if n in animated:
                return True
            n = int(parents[n])
        return False

    joint_set = set(bind_of_node)
    # unskinned meshes below an animated node or a joint move rigidly with the nearest one
    rigid_target = {}
    for n in mesh_nodes:
        if n in skin_of:
            continue
        a = n
        while a >= 0 and a not in joint_set and a not in animated:
            a = int(parents[a])
        if a >= 0:
            rigid_target[n] = a
            if a not in joint_set:
                joint_set.add(a)
                bind_of_node[a] = world[a]
    # static meshes: bound to the first joint when nothing moves it, else to their own (static)
    # top-level node, added as a joint, so they stay put in every clip
    static = [n for n in mesh_nodes if n not in skin_of and n not in rigid_target]
    if static and joint_set:
        pos = {n: i for i, n in enumerate(order)}
        first = min(joint_set, key=pos.get)
        if not under_animated(first):
            for n in static:
                rigid_target[n] = first
        else:
            for n in static:
                top = n
                while parents[top] >= 0:
                    top = int(parents[top])
                rigid_target[n] = top
                if top not in joint_set:
                    joint_set.add(top)
                    bind_of_node[top] = world[top]
            r.warnings.append(f"{len(static)} static mesh node(s) bound to their own static top-level "
                              "node (added as a joint) because the skeleton root is animated")
    return rigid_target


def _joint_tree(r: _Reader, order, parents, bind_of_node: dict):
    """(joint nodes in topological order, {node: joint index}, rig parents, rigid bind frames, inverse bind scales)."""
    joint_set = set(bind_of_node)
    has_rig = bool(joint_set)
    joint_nodes = [n for n in order if n in joint_set]
    jindex = {n: j for j, n in enumerate(joint_nodes)}
    rig_parents = np.full(len(joint_nodes), -1, np.int64)
    for j, n in enumerate(joint_nodes):
        a = int(parents[n])
        while a >= 0 and a not in jindex:
            a = int(parents[a])
        rig_parents[j] = jindex[a] if a >= 0 else -1
    Bfull = np.stack([bind_of_node[n] for n in joint_nodes]) if has_rig else np.zeros((0, 4, 4))
    M3 = Bfull[:, :3, :3]
    if has_rig and np.any(np.abs(np.linalg.det(M3)) < 1e-30):
        r.fail("a joint's bind frame is singular (zero scale)")
    Rb = nearest_rotation(M3) if has_rig else M3
    if has_rig and np.any(np.linalg.det(M3) < 0):
        r.warnings.append("a joint's bind frame is mirrored (negative scale); its rest frame is not exact")
    S = np.swapaxes(Rb, -1, -2) @ M3  # B = [Rb S | t]
    S_inv = np.tile(np.eye(4), (len(joint_nodes), 1, 1))
    if has_rig:
        S_inv[:, :3, :3] = np.linalg.inv(S)
    bind_rigid = Bfull.copy()
    bind_rigid[:, :3, :3] = Rb
    if has_rig and not (np.isfinite(bind_rigid).all() and np.abs(bind_rigid[:, :3, 3]).max() < MAX_COORDINATE):
        r.fail("joint bind frames are not finite or absurdly far away")
    return joint_nodes, jindex, rig_parents, bind_rigid, S_inv


def _primitive_skin(r: _Reader, n: int, P, nv: int, where: str, attrs: dict, skel: dict, wstats: dict):
    """(per-vertex (4, 4) bind matrices, or one for the whole primitive; skin joints; skin weights) of a primitive."""
    skin_of, skin_joints, skin_ibm = skel["skin_of"], skel["skin_joints"], skel["skin_ibm"]
    bind_of_node, jindex = skel["bind_of_node"], skel["jindex"]
    rigid_target, world = skel["rigid_target"], skel["world"]
    sj = sw = None
    if n in skin_of:
        si = skin_of[n]
        jl = skin_joints[si]
        jj, ww = _weights_sets(r, attrs, nv, where)
        if jj is None:
            r.warnings.append(f"{where}: skinned without JOINTS_0/WEIGHTS_0; bound to the skin's first joint")
            jj, ww = np.zeros((nv, 1), np.int64), np.ones((nv, 1))
        jj, ww = _clean_weights(r, P, jj, ww, len(jl), where, wstats)
        rj = np.array([jindex[x] for x in jl], np.int64)[jj]
        K = np.stack([bind_of_node[x] for x in jl]) @ skin_ibm[si]  # bind skin matrices
        Mv = np.einsum("vk,vkab->vab", ww, K[jj])
        sj, sw = rj, ww
    else:
        if n in rigid_target:
            a = rigid_target[n]
            # keep the part's offset to its joint: bind = B_a @ inv(rest node a) @ world[n]
            Mn = bind_of_node[a] @ np.linalg.inv(world[a]) @ world[n]
            sj, sw = np.full((nv, 1), jindex[a], np.int64), np.ones((nv, 1))
        else:
            Mn = world[n]  # no rig at all
        Mv = np.broadcast_to(Mn, (nv, 4, 4))
    if nv and np.abs(Mv - Mv[:1]).max() <= 1e-12 * (1 + np.abs(Mv[0]).max()):
        Mv = Mv[:1]  # one matrix for the whole primitive (rigid, or a skin at its bind)
    return Mv, sj, sw


def _add_primitive(r: _Reader, acc, n: int, mi: int, pi: int, prim: dict, skel: dict, wstats: dict,
                   nt: int) -> None:
    """One triangle primitive of mesh node ``n`` in world space (bind pose), with its look, skin and ``nt`` morph
    targets' deltas."""
    meshes = r.doc.get("meshes") or []
    where = f"mesh {mi} ({meshes[mi].get('name', '')!r}) primitive {pi}"
    attrs = prim.get("attributes") or {}
    if "POSITION" not in attrs:
        r.warnings.append(f"{where}: no POSITION; skipped")
        return
    P = r.accessor(attrs["POSITION"]).astype(np.float64)
    if P.shape[1] != 3:
        r.fail(f"{where}: POSITION must be VEC3")
    nv = P.shape[0]
    f = _triangles(r, prim, nv, where)
    if f is None:
        r.warnings.append(f"{where}: mode {prim.get('mode')} (points/lines) skipped")
        return
    Nrm = r.accessor(attrs["NORMAL"]).astype(np.float64) if "NORMAL" in attrs else None
    if Nrm is not None and Nrm.shape != (nv, 3):
        Nrm = None
    factor, src, tc, tt = _material_info(r, prim.get("material"))
    uv = None
    if src is not None and f"TEXCOORD_{tc}" in attrs:
        uv = r.accessor(attrs[f"TEXCOORD_{tc}"]).astype(np.float64)
        uv = np.nan_to_num(_uv_transform(uv, tt), nan=0.0, posinf=0.0, neginf=0.0) if uv.shape == (nv, 2) else None
    col = np.broadcast_to(factor[:3], (nv, 3)).copy()
    if "COLOR_0" in attrs:
        c0 = r.accessor(attrs["COLOR_0"]).astype(np.float64)
        if c0.shape[0] == nv and c0.shape[1] in (3, 4):
            col = col * np.clip(np.nan_to_num(c0[:, :3], nan=1.0), 0, None)
    Mv, sj, sw = _primitive_skin(r, n, P, nv, where, attrs, skel, wstats)
    A3 = Mv[:, :3, :3]
    Pw = P @ A3[0].T + Mv[0, :3, 3] if len(Mv) == 1 else np.einsum("vab,vb->va", A3, P) + Mv[:, :3, 3]
    det = np.linalg.det(A3)
    if Nrm is not None:
        okd = np.abs(det) > 1e-30
        Nw = np.full_like(Nrm, np.nan)
        if len(Mv) == 1:
            if okd[0]:
                Nw = Nrm @ np.linalg.inv(A3[0])  # inverse transpose, applied to row vectors
        elif okd.any():
            Nw[okd] = np.einsum("vab,vb->va", np.linalg.inv(A3[okd]).swapaxes(-1, -2), Nrm[okd])
        Nrm = Nw / np.maximum(np.linalg.norm(Nw, axis=1, keepdims=True), 1e-20)
    if f.shape[0] and np.median(det) < 0:
        f = f[:, [0, 2, 1]]
    acc.add(Pw, f, Nrm, uv, col, src, sj, sw)
    acc.origin.append((n, mi, pi))
    if nt:
        D = np.zeros((nt, nv, 3))
        for k, tg in enumerate((prim.get("targets") or [])[:nt]):
            if isinstance(tg, dict) and "POSITION" in tg:
                d = r.accessor(tg["POSITION"]).astype(np.float64)
                if d.shape != (nv, 3):
                    r.fail(f"{where}: morph target {k} POSITION must be VEC3 with one per vertex")
                D[k] = np.nan_to_num(d @ A3[0].T if len(Mv) == 1 else np.einsum("vab,vb->va", A3, d))
        acc.morph.append(D)
    else:
        acc.morph.append(None)


def _weight_warnings(r: _Reader, wstats: dict) -> None:
    if wstats["bad"]:
        r.warnings.append(f"{wstats['bad']} vertex/vertices had NaN/Inf/negative skin weights; zeroed")
    if wstats["zero"]:
        r.warnings.append(f"{wstats['zero']} vertex/vertices had no usable skin weight; copied from the "
                          "nearest weighted vertex")
    if wstats["orphan"]:
        r.warnings.append(f"{wstats['orphan']} vertex/vertices had no weighted neighbour; bound to the skin's "
                          "first joint")
    if wstats["sum"]:
        s = np.concatenate(wstats["sum"])
        r.warnings.append(f"{s.size} vertex/vertices had skin weights summing to "
                          f"{float(s.min()):.3g}..{float(s.max()):.3g}; renormalised")


def _merged_vertices(r: _Reader, acc):
    """(all vertices, faces renumbered to the used ones, used vertex indices, primitive of each face): degenerate
    faces and unused vertices dropped, the rest checked."""
    if not acc.V:
        r.fail("contains no triangle primitives")
    V = np.concatenate(acc.V)
    F = np.concatenate(acc.F)
    prim_of_face = np.concatenate(acc.prim_face)
    if F.shape[0] == 0:
        r.fail("meshes have 0 faces")
    good = (F[:, 0] != F[:, 1]) & (F[:, 1] != F[:, 2]) & (F[:, 0] != F[:, 2])
    if not good.all():
        r.warnings.append(f"dropped {int((~good).sum())} degenerate face(s) with a repeated vertex")
        F, prim_of_face = F[good], prim_of_face[good]
        if F.shape[0] == 0:
            r.fail("meshes have 0 non-degenerate faces")
    used = np.zeros(V.shape[0], bool)
    used[F.reshape(-1)] = True
    finite = np.all(np.isfinite(V), 1)
    if not finite[used].all():
        r.fail(f"{int((~finite[used]).sum())} vertex position(s) used by faces are NaN/Inf")
    n_unused = int((~used).sum())
    if n_unused:
        nf = int((~finite).sum())
        r.warnings.append(f"dropped {n_unused} vertex/vertices not used by any face"
                          + (f" ({nf} with NaN/Inf positions)" if nf else ""))
    remap = np.cumsum(used) - 1
    F = remap[F]
    keep = np.nonzero(used)[0]
    Vk = V[keep]
    if np.abs(Vk).max() > MAX_COORDINATE:
        r.fail(f"vertex positions reach {np.abs(Vk).max():.3g}, beyond the sane limit {MAX_COORDINATE:g}")
    diag = float(np.linalg.norm(Vk.max(0) - Vk.min(0)))
    if not diag > 0:
        r.fail("mesh has zero size (all vertices coincide)")

    return V, F, keep, prim_of_face


def _skin_arrays(acc, keep):
    """(V, 4) skin joints and weights of the kept vertices, weights normalised."""
    V = sum(len(v) for v in acc.V)
    SJ = np.zeros((V, 4), np.int64)
    SW = np.zeros((V, 4))
    off = 0
    for sj, sw, v in zip(acc.SJ, acc.SW, acc.V):
        k = sj.shape[1]
        SJ[off:off + len(v), :k], SW[off:off + len(v), :k] = sj, sw
        off += len(v)
    SJ, SW = SJ[keep], SW[keep]
    SW = SW / SW.sum(1, keepdims=True)
    SJ = np.where(SW > 0, SJ, 0)
    return SJ, SW


def _morph_targets(r: _Reader, acc, mesh_nodes: list, keep, n_targets_of):
    """(target names, {node: (first target, count, default weights)}, (K, V, 3) deltas in Blender world or None)."""
    nodes, meshes = r.doc.get("nodes") or [], r.doc.get("meshes") or []
    V = sum(len(v) for v in acc.V)
    morphs, morph_nodes, K = [], {}, 0
    for n in mesh_nodes:
        nt = n_targets_of(n)
        if not nt:
            continue
        me = meshes[nodes[n]["mesh"]]
        tn = (me.get("extras") or {}).get("targetNames") or []
        dw = np.asarray(nodes[n].get("weights", me.get("weights", [0.0] * nt)), np.float64).reshape(-1)
        dw = np.nan_to_num(np.resize(dw, nt) if dw.size else np.zeros(nt))
        morph_nodes[n] = (K, nt, dw)
        morphs += [str(tn[k]) if k < len(tn) else f"{me.get('name') or f'node{n}'}.target{k}" for k in range(nt)]
        K += nt
    morph_deltas = None
    if K:
        Dall = np.zeros((K, V, 3), np.float32)
        off = 0
        for (n, _, _), D, v in zip(acc.origin, acc.morph, acc.V):
            if D is not None:
                k0, nt, _ = morph_nodes[n]
                Dall[k0:k0 + nt, off:off + len(v)] = D
            off += len(v)
        morph_deltas = np.ascontiguousarray((Dall[:, keep] @ GLTF_TO_BLENDER.T).astype(np.float32))
    return morphs, morph_nodes, morph_deltas


def _build(r: _Reader) -> Asset:
    doc = r.doc
    nodes = doc.get("nodes") or []
    meshes = doc.get("meshes") or []
    if not meshes:
        r.fail("contains no meshes")
    parents, order, trs, local, world = _node_locals(r)
    scene_nodes = _scene_nodes(r, parents, order)
    mesh_nodes = [n for n in scene_nodes if isinstance(nodes[n].get("mesh"), int)]
    if not mesh_nodes:
        r.fail("no node of the scene instances a mesh")
    inst = [n for n in mesh_nodes if "EXT_mesh_gpu_instancing" in (nodes[n].get("extensions") or {})]
    if inst:
        r.warnings.append(f"{len(inst)} node(s) use EXT_mesh_gpu_instancing; only the node itself is loaded, "
                          "not its instances")

    def n_targets_of(n):
        mi = nodes[n].get("mesh")
        if not isinstance(mi, int) or not 0 <= mi < len(meshes):
            return 0
        return max((len(p.get("targets") or []) for p in meshes[mi].get("primitives") or []), default=0)

    clips = _read_clips(r, len(nodes), n_targets_of)
    for c in clips:
        bad = [ch for ch in c.channels if trs[ch.node] is None]
        if bad:
            r.warnings.append(f"clip {c.name!r}: {len(bad)} channel(s) target nodes given by a matrix; "
                              "ignored (glTF spec)")
            c.channels = [ch for ch in c.channels if trs[ch.node] is not None]
    animated = {ch.node for c in clips for ch in c.channels}

    skin_of, skin_joints, skin_ibm = _skins(r, mesh_nodes)
    bind_of_node = _bind_frames(r, mesh_nodes, skin_of, skin_joints, skin_ibm, world)
    rigid_target = _rigid_targets(r, mesh_nodes, skin_of, bind_of_node, parents, order, animated, world)
    joint_nodes, jindex, rig_parents, bind_rigid, S_inv = _joint_tree(r, order, parents, bind_of_node)
    has_rig = bool(bind_of_node)

    acc = _Prims()
    wstats = {"bad": 0, "zero": 0, "sum": [], "orphan": 0}
    skel = dict(skin_of=skin_of, skin_joints=skin_joints, skin_ibm=skin_ibm, bind_of_node=bind_of_node,
                jindex=jindex, rigid_target=rigid_target, world=world)
    for n in mesh_nodes:
        mi = nodes[n]["mesh"]
        if not 0 <= mi < len(meshes):
            r.fail(f"node {n}: mesh {mi} does not exist")
        for pi, prim in enumerate(meshes[mi].get("primitives") or []):
            _add_primitive(r, acc, n, mi, pi, prim, skel, wstats, n_targets_of(n))
    _weight_warnings(r, wstats)
    V, F, keep, prim_of_face = _merged_vertices(r, acc)
    Vk = V[keep]
    normals = np.concatenate([x if x is not None else np.full((len(v), 3), np.nan)
                              for x, v in zip(acc.N, acc.V)])[keep]
    ok = np.all(np.isfinite(normals), 1)
    if not ok.all():
        vn = vertex_normals(Vk, F)
        normals[~ok] = vn[~ok]

    color = linear_to_srgb(np.concatenate(acc.C)[keep][F])  # (F, 3, 3)
    mesh_uv, texture = _assemble_texture(r, F, keep, prim_of_face, acc.UV, acc.V, acc.src)

    Cm = GLTF_TO_BLENDER
    Vb = Vk @ Cm.T
    Nb = normals @ Cm.T
    mesh = Mesh(Vb, F, normals=Nb, uv=mesh_uv, texture=texture, color=color, part_ids=_part_ids(Vb, F),
                name=Path(r.path).stem)

    rig = None
    if has_rig:
        SJ, SW = _skin_arrays(acc, keep)
        names = _unique_names([nodes[n].get("name") or f"node{n}" for n in joint_nodes])
        rest_b = np.einsum("ab,jbc->jac", _C4, bind_rigid)
        rig = Rig(names, rig_parents, rest_b, SJ, SW, meta={"source": "gltf", "nodes": list(joint_nodes)})
    morphs, morph_nodes, morph_deltas = _morph_targets(r, acc, mesh_nodes, keep, n_targets_of)
    sc = _Scene(parents, order, trs, local, joint_nodes, rig_parents, bind_rigid, S_inv, clips,
                morph_nodes, morph_deltas)
    keep_clips = [c for c in clips if has_rig or (c.morph and morph_nodes)]
    if clips and not keep_clips:
        r.warnings.append("animations ignored: nothing skinned or animated carries a mesh")
    sc.clips = keep_clips
    infos = [ClipInfo(c.name, float(c.end - c.start), len(c.channels) + len(c.morph)) for c in keep_clips]
    if any(c.morph for c in keep_clips):
        r.warnings.append("clips animate morph targets: sample_clip gives joint motion only; "
                          "sample_vertices applies both")
    src = np.concatenate([np.column_stack([np.broadcast_to(np.array(o), (len(v), 3)), np.arange(len(v))])
                          for o, v in zip(acc.origin, acc.V)])[keep].astype(np.int64)
    return Asset(mesh, rig, infos, r.warnings, r.path, sc, morphs, src)


class _Prims:
    """Per-primitive arrays collected before merging."""

    def __init__(self):
        self.V, self.F, self.N, self.UV, self.C, self.src, self.SJ, self.SW, self.prim_face = ([] for _ in range(9))
        self.origin = []  # (node, mesh, primitive) of each entry
        self.morph = []  # (n targets of the node, nv, 3) bind-space deltas or None
        self.off = 0

    def add(self, P, f, N, uv, col, src, sj, sw):
        self.prim_face.append(np.full(f.shape[0], len(self.V)))
        self.V.append(P)
        self.F.append(f + self.off)
        self.N.append(N)
        self.UV.append(uv)
        self.C.append(col)
        self.src.append(src if uv is not None else None)
        self.SJ.append(sj if sj is not None else np.zeros((len(P), 1), np.int64))
        self.SW.append(sw if sw is not None else np.ones((len(P), 1)))
        self.off += len(P)


def _clean_weights(r, P, jj, ww, n_joints, where, stats):
    """Top-4 joints/weights per vertex, NaN/negative zeroed, empty rows from nearest neighbour, sum 1."""
    ww = np.asarray(ww, np.float64)
    bad = ~np.isfinite(ww) | (ww < 0)
    stats["bad"] += int(bad.any(1).sum())
    ww = np.where(bad, 0.0, ww)
    oor = (jj < 0) | (jj >= n_joints)
    if np.any(ww[oor] > 0):
        r.fail(f"{where}: joint index {int(jj[oor & (ww > 0)].max())} out of range of its skin's {n_joints} joints")
    jj = np.where(oor, 0, jj)
    if jj.shape[1] > 4:  # merge duplicate joints, then keep the 4 largest
        dense = np.zeros((len(jj), n_joints))
        np.add.at(dense, (np.repeat(np.arange(len(jj)), jj.shape[1]), jj.reshape(-1)), ww.reshape(-1))
        jj = np.argsort(-dense, 1)[:, :4]
        ww = np.take_along_axis(dense, jj, 1)
    s = ww.sum(1)
    zero = s <= 1e-12
    if zero.any():
        stats["zero"] += int(zero.sum())
        good = np.nonzero(~zero & np.all(np.isfinite(P), 1))[0]
        if good.size:
            from scipy.spatial import cKDTree

            q = np.nan_to_num(P[zero])
            _, nn = cKDTree(P[good]).query(q)
            jj[zero], ww[zero] = jj[good[nn]], ww[good[nn]]
        else:
            stats["orphan"] += int(zero.sum())
            jj[zero], ww[zero] = 0, 0
            ww[zero, 0] = 1
        s = ww.sum(1)
    off = np.abs(s - 1) > 1e-3
    if off.any():
        stats["sum"].append(s[off])
    ww = ww / s[:, None]
    return jj, ww


def _assemble_texture(r, F, keep, prim_of_face, UV_list, V_list, texinfo_of):
    """Per-corner UV (Blender v-up) and one texture (H, W, 3) or (None, None)."""
    face_counts: dict = {}
    for p, src in enumerate(texinfo_of):
        if src is not None and UV_list[p] is not None:
            face_counts[src] = face_counts.get(src, 0) + int((prim_of_face == p).sum())
    if not face_counts:
        return None, None
    src = max(face_counts, key=face_counts.get)
    tex = _decode_image(r, src)
    if tex is None:
        return None, None
    if len(face_counts) > 1:
        r.warnings.append(f"{len(face_counts)} base-colour textures; only image {src} (most faces) is kept")
    UV = np.concatenate([u if u is not None else np.zeros((len(v), 2)) for u, v in zip(UV_list, V_list)])[keep]
    uvc = UV[F]  # (F, 3, 2), glTF convention (v down)
    textured = np.array([texinfo_of[p] == src and UV_list[p] is not None for p in range(len(texinfo_of))])[prim_of_face]
    if not textured.all():
        inside = uvc[textured].min() >= -1e-4 and uvc[textured].max() <= 1 + 1e-4
        if inside:
            H, W = tex.shape[:2]
            strip = max(2, H // 64)
            tex = np.concatenate([tex, np.ones((strip, W, 3), np.float32)], 0)
            Hn = H + strip
            uvc = uvc.copy()
            uvc[..., 1] = uvc[..., 1] * (H / Hn)
            uvc[~textured] = np.array([0.5, (H + strip * 0.5) / Hn])
        else:
            r.warnings.append("untextured faces share the texture (textured UVs leave [0, 1]); "
                              "they sample it at (0, 0)")
            uvc = uvc.copy()
            uvc[~textured] = 0
    out = uvc.copy()
    out[..., 1] = 1 - uvc[..., 1]
    return out, tex


def _part_ids(V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """(V,) connected-component id after welding coincident positions."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    diag = float(np.linalg.norm(V.max(0) - V.min(0))) if len(V) else 1.0
    q = np.round(V / max(diag * 1e-6, 1e-12)).astype(np.int64)
    _, weld = np.unique(q, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    nw = int(weld.max()) + 1 if len(weld) else 0
    e = weld[F]
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 2]])
    g = coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(nw, nw))
    _, lab = connected_components(g, directed=False)
    return lab[weld].astype(np.int32)


def _unique_names(names: list) -> list:
    out, seen = [], set()
    for n in names:
        n = str(n) or "joint"
        base, k = n, 1
        while n in seen:
            n, k = f"{base}.{k:03d}", k + 1
        seen.add(n)
        out.append(n)
    return out
