"""Independent glTF evaluation for tests, written straight from the spec (no code shared with io.gltf).

Reads GLB/.gltf accessors itself, evaluates the node hierarchy at a time t (LINEAR with scipy's
Slerp, STEP, CUBICSPLINE) and skins vertices as ``sum_j w_j * jointWorld_j(t) @ IBM_j @ v``.
"""
from __future__ import annotations

import base64
import json
import os
import struct

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

C = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], float)  # glTF +Y up -> Blender +Z up
_DT = {5120: "<i1", 5121: "<u1", 5122: "<i2", 5123: "<u2", 5125: "<u4", 5126: "<f4"}
_NC = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}


class Doc:
    def __init__(self, path):
        data = open(path, "rb").read()
        self.folder = os.path.dirname(path)
        self.bin = None
        if data[:4] == b"glTF":
            n = struct.unpack_from("<I", data, 12)[0]
            self.j = json.loads(data[20:20 + n])
            off = 20 + n
            if off + 8 <= len(data):
                m = struct.unpack_from("<I", data, off)[0]
                self.bin = data[off + 8: off + 8 + m]
        else:
            self.j = json.loads(data)
        self.bufs = []
        for b in self.j.get("buffers", []):
            uri = b.get("uri")
            if uri is None:
                self.bufs.append(self.bin)
            elif uri.startswith("data:"):
                self.bufs.append(base64.b64decode(uri.split(",", 1)[1]))
            else:
                self.bufs.append(open(os.path.join(self.folder, uri), "rb").read())
        nodes = self.j["nodes"]
        self.parent = {c: i for i, n in enumerate(nodes) for c in n.get("children", [])}

    def acc(self, i):
        a = self.j["accessors"][i]
        dt = np.dtype(_DT[a["componentType"]])
        nc = _NC[a["type"]]
        out = np.zeros((a["count"], nc))
        if "bufferView" in a:
            bv = self.j["bufferViews"][a["bufferView"]]
            buf = self.bufs[bv["buffer"]]
            start = bv.get("byteOffset", 0) + a.get("byteOffset", 0)
            stride = bv.get("byteStride", dt.itemsize * nc)
            if stride == dt.itemsize * nc:
                out[:] = np.frombuffer(buf, dt, a["count"] * nc, start).reshape(-1, nc)
            else:
                for k in range(a["count"]):
                    out[k] = np.frombuffer(buf, dt, nc, start + k * stride)
        if "sparse" in a:
            sp = a["sparse"]
            ii = sp["indices"]
            bv = self.j["bufferViews"][ii["bufferView"]]
            idx = np.frombuffer(self.bufs[bv["buffer"]], np.dtype(_DT[ii["componentType"]]), sp["count"],
                                bv.get("byteOffset", 0) + ii.get("byteOffset", 0))
            vv = sp["values"]
            bv = self.j["bufferViews"][vv["bufferView"]]
            vals = np.frombuffer(self.bufs[bv["buffer"]], dt, sp["count"] * nc,
                                 bv.get("byteOffset", 0) + vv.get("byteOffset", 0)).reshape(-1, nc)
            out[idx.astype(int)] = vals
        if a.get("normalized"):
            out = np.maximum(out / np.iinfo(dt).max, -1)
        return out

    def channels(self, anim_index):
        an = self.j["animations"][anim_index]
        out = {}
        for ch in an["channels"]:
            tg = ch["target"]
            s = an["samplers"][ch["sampler"]]
            out.setdefault(tg["node"], {})[tg["path"]] = (
                self.acc(s["input"])[:, 0], self.acc(s["output"]), s.get("interpolation", "LINEAR"))
        return out

    def clip_start(self, anim_index):
        return min(v[0][0] for d in self.channels(anim_index).values() for v in d.values())


def morph_weights(doc, n, chans, t):
    """Morph weights of mesh node n at time t: animated, else node/mesh defaults, else zeros."""
    nd = doc.j["nodes"][n]
    me = doc.j["meshes"][nd["mesh"]]
    nt = max(len(p.get("targets", [])) for p in me["primitives"])
    w = np.array(nd.get("weights", me.get("weights", [0.0] * nt)), float)
    ch = (chans.get(n) or {}).get("weights")
    if ch is not None:
        times, vals, interp = ch
        K = len(times)
        vals = vals.reshape(K, 3, nt) if interp == "CUBICSPLINE" else vals.reshape(K, nt)
        w = _interp("weights", times, vals.reshape(K, -1), interp, t)
    return w


def _interp(path, times, vals, interp, t):
    t = float(np.clip(t, times[0], times[-1]))
    if interp == "CUBICSPLINE":
        K = len(times)
        v = vals.reshape(K, 3, -1)
        i = int(np.clip(np.searchsorted(times, t, "right") - 1, 0, max(K - 2, 0)))
        if K == 1:
            out = v[0, 1]
        else:
            td = times[i + 1] - times[i]
            u = (t - times[i]) / td
            out = ((2 * u**3 - 3 * u**2 + 1) * v[i, 1] + td * (u**3 - 2 * u**2 + u) * v[i, 2]
                   + (-2 * u**3 + 3 * u**2) * v[i + 1, 1] + td * (u**3 - u**2) * v[i + 1, 0])
        return out / np.linalg.norm(out) if path == "rotation" else out
    if interp == "STEP":
        i = int(np.searchsorted(times, t, "right") - 1)
        return vals[max(i, 0)]
    if len(times) == 1:
        return vals[0]
    if path == "rotation":
        return Slerp(times, Rotation.from_quat(vals))([t]).as_quat()[0]
    return np.array([np.interp(t, times, vals[:, k]) for k in range(vals.shape[1])])


def node_local(nd, chans, t):
    if "matrix" in nd:
        return np.array(nd["matrix"], float).reshape(4, 4).T
    tr = np.array(nd.get("translation", [0, 0, 0]), float)
    q = np.array(nd.get("rotation", [0, 0, 0, 1]), float)
    s = np.array(nd.get("scale", [1, 1, 1]), float)
    for path, (times, vals, interp) in (chans or {}).items():
        if path == "weights":
            continue
        v = _interp(path, times, vals, interp, t)
        if path == "translation":
            tr = v
        elif path == "rotation":
            q = v
        else:
            s = v
    M = np.eye(4)
    M[:3, :3] = Rotation.from_quat(q).as_matrix() * s
    M[:3, 3] = tr
    return M


def worlds(doc, chans, t):
    nodes = doc.j["nodes"]
    W = {}

    def w(i):
        if i not in W:
            L = node_local(nodes[i], chans.get(i), t)
            W[i] = L if i not in doc.parent else w(doc.parent[i]) @ L
        return W[i]

    return [w(i) for i in range(len(nodes))]


def skinned_positions(doc, vertex_source, chans, t):
    """(V, 3) Blender-world positions at time t for the asset's vertex provenance rows.

    Skinned primitives: spec formula.  Rigid/static ones: node world matrix.  Rows whose file
    weights are all zero/NaN come back as NaN (the spec collapses them; the loader repairs them).
    """
    W = worlds(doc, chans, t)
    nodes = doc.j["nodes"]
    out = np.full((len(vertex_source), 3), np.nan)
    keys = {tuple(r) for r in vertex_source[:, :3]}
    for n, mi, pi in keys:
        sel = np.all(vertex_source[:, :3] == [n, mi, pi], 1)
        idx = vertex_source[sel, 3]
        prim = doc.j["meshes"][mi]["primitives"][pi]
        at = prim["attributes"]
        v = doc.acc(at["POSITION"])[idx]
        if prim.get("targets"):
            w = morph_weights(doc, n, chans, t)
            for k, tg in enumerate(prim["targets"]):
                if "POSITION" in tg:
                    v = v + w[k] * doc.acc(tg["POSITION"])[idx]
        if "skin" in nodes[n]:
            sk = doc.j["skins"][nodes[n]["skin"]]
            jl = sk["joints"]
            ibm = (doc.acc(sk["inverseBindMatrices"]).reshape(-1, 4, 4).transpose(0, 2, 1)
                   if "inverseBindMatrices" in sk else np.tile(np.eye(4), (len(jl), 1, 1)))
            J = doc.acc(at["JOINTS_0"])[idx].astype(int)
            Wt = doc.acc(at["WEIGHTS_0"])[idx]
            Wt = np.where(np.isfinite(Wt) & (Wt > 0), Wt, 0)
            s = Wt.sum(1, keepdims=True)
            Wt = np.where(s > 0, Wt / np.where(s > 0, s, 1), np.nan)
            Mj = np.stack([W[j] for j in jl]) @ ibm
            Mv = np.einsum("vk,vkab->vab", Wt, Mj[J])
        else:
            Mv = np.broadcast_to(W[n], (len(idx), 4, 4))
        out[sel] = np.einsum("vab,vb->va", Mv[:, :3, :3], v) + Mv[:, :3, 3]
    return out @ C.T
