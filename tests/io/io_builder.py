"""Tiny glTF writer for tests: build small documents with exactly the features a test needs."""
from __future__ import annotations

import base64
import json
import struct

import numpy as np

_CT = {np.dtype("float32"): 5126, np.dtype("uint16"): 5123, np.dtype("uint32"): 5125, np.dtype("uint8"): 5121}
_TYPE = {1: "SCALAR", 2: "VEC2", 3: "VEC3", 4: "VEC4", 16: "MAT4"}


class Builder:
    def __init__(self):
        self.j = {"asset": {"version": "2.0"}, "buffers": [], "bufferViews": [], "accessors": [],
                  "nodes": [], "meshes": [], "scenes": [{"nodes": []}], "scene": 0}
        self.blob = bytearray()

    def accessor(self, arr, normalized=False, minmax=False) -> int:
        arr = np.ascontiguousarray(arr)
        if arr.ndim == 1:
            arr = arr[:, None]
        while len(self.blob) % 4:
            self.blob.append(0)
        off = len(self.blob)
        self.blob += arr.tobytes()
        self.j["bufferViews"].append({"buffer": 0, "byteOffset": off, "byteLength": arr.nbytes})
        a = {"bufferView": len(self.j["bufferViews"]) - 1, "componentType": _CT[arr.dtype],
             "count": int(arr.shape[0]), "type": _TYPE[arr.shape[1]]}
        if normalized:
            a["normalized"] = True
        if minmax:
            a["min"] = arr.min(0).tolist()
            a["max"] = arr.max(0).tolist()
        self.j["accessors"].append(a)
        return len(self.j["accessors"]) - 1

    def node(self, parent=None, root=False, **kw) -> int:
        self.j["nodes"].append(dict(kw))
        i = len(self.j["nodes"]) - 1
        if parent is not None:
            self.j["nodes"][parent].setdefault("children", []).append(i)
        if root:
            self.j["scenes"][0]["nodes"].append(i)
        return i

    def mesh(self, positions, faces, joints=None, weights=None, material=None, extra=None) -> int:
        attrs = {"POSITION": self.accessor(np.asarray(positions, np.float32), minmax=True)}
        if joints is not None:
            attrs["JOINTS_0"] = self.accessor(np.asarray(joints, np.uint16))
            attrs["WEIGHTS_0"] = self.accessor(np.asarray(weights, np.float32))
        attrs.update(extra or {})
        prim = {"attributes": attrs, "indices": self.accessor(np.asarray(faces, np.uint32).reshape(-1))}
        if material is not None:
            prim["material"] = material
        self.j["meshes"].append({"primitives": [prim]})
        return len(self.j["meshes"]) - 1

    def skin(self, joints, ibm=None) -> int:
        sk = {"joints": list(joints)}
        if ibm is not None:
            sk["inverseBindMatrices"] = self.accessor(
                np.ascontiguousarray(np.asarray(ibm, np.float32).transpose(0, 2, 1)).reshape(-1, 16))
        self.j.setdefault("skins", []).append(sk)
        return len(self.j["skins"]) - 1

    def animation(self, channels, name="clip") -> int:
        """channels: list of (node, path, times, values, interpolation)."""
        an = {"name": name, "channels": [], "samplers": []}
        for node, path, times, values, interp in channels:
            an["samplers"].append({"input": self.accessor(np.asarray(times, np.float32), minmax=True),
                                   "output": self.accessor(np.asarray(values, np.float32)),
                                   "interpolation": interp})
            an["channels"].append({"sampler": len(an["samplers"]) - 1, "target": {"node": node, "path": path}})
        self.j.setdefault("animations", []).append(an)
        return len(self.j["animations"]) - 1

    def glb(self) -> bytes:
        j = dict(self.j)
        j["buffers"] = [{"byteLength": len(self.blob)}]
        js = json.dumps(j).encode()
        js += b" " * (-len(js) % 4)
        bn = bytes(self.blob) + b"\0" * (-len(self.blob) % 4)
        total = 12 + 8 + len(js) + 8 + len(bn)
        return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
                + struct.pack("<II", len(bn), 0x004E4942) + bn)

    def write_glb(self, path) -> str:
        open(path, "wb").write(self.glb())
        return str(path)

    def write_gltf(self, path, bin_uri="data.bin", data_uri=False) -> str:
        j = json.loads(json.dumps(self.j))
        if data_uri:
            j["buffers"] = [{"byteLength": len(self.blob),
                             "uri": "data:application/octet-stream;base64,"
                                    + base64.b64encode(bytes(self.blob)).decode()}]
        else:
            j["buffers"] = [{"byteLength": len(self.blob), "uri": bin_uri}]
            import os

            target = os.path.join(os.path.dirname(str(path)), bin_uri)
            if "/" not in bin_uri and ":" not in bin_uri:
                open(target, "wb").write(bytes(self.blob))
        open(path, "w").write(json.dumps(j))
        return str(path)


def split_glb(data: bytes):
    """(json dict, bin bytes) of a GLB."""
    n = struct.unpack_from("<I", data, 12)[0]
    j = json.loads(data[20:20 + n])
    off = 20 + n
    m = struct.unpack_from("<I", data, off)[0]
    return j, data[off + 8: off + 8 + m]


def join_glb(j: dict, bn: bytes) -> bytes:
    js = json.dumps(j).encode()
    js += b" " * (-len(js) % 4)
    bn = bn + b"\0" * (-len(bn) % 4)
    total = 12 + 8 + len(js) + 8 + len(bn)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<II", len(js), 0x4E4F534A) + js
            + struct.pack("<II", len(bn), 0x004E4942) + bn)


def quat(axis, angle):
    axis = np.asarray(axis, float)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([axis * np.sin(angle / 2), [np.cos(angle / 2)]])
