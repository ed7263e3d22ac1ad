"""No file leaves its folder: every file a mesh file names must lie inside that mesh file's folder.

Run before any importer (the engine's readers and Blender's) sees the file, so that neither can
read, embed or copy a file the user did not hand over.  The rule, for every reference:

* URL schemes other than ``data:`` (``file:``, ``http:`` ...) are refused;
* absolute paths (``/x``, ``\\x``, ``C:x``) are refused;
* after joining with the folder, percent-decoding (glTF) and resolving ``..`` and symlinks, the
  path must still lie inside the folder;
* an existing path must be a regular file (not a folder, FIFO or device); a missing file is left
  to the importer (nothing is read).

References checked: glTF (.gltf and .glb JSON) every ``uri`` anywhere in the document (images,
buffers and any extension object, at any depth); OBJ every ``mtllib`` (and the old ``maplib`` /
``call``) and, in each MTL, every ``map_*``, ``bump``, ``disp``, ``decal``, ``refl`` and ``norm``
statement (options such as ``-bm 0.5`` skipped, the rest of the line and each of its words checked);
PLY ``comment TextureFile``.  FBX is refused as a mesh input (its embedded paths are not parsed).
Errors are one-line errors.InputError naming the file and the reference.
"""
from __future__ import annotations

import json
import os
import re
import struct
import urllib.parse
from typing import Iterator, Optional

from ..errors import InputError

__all__ = ["resolve_inside", "check_mesh_file", "gltf_uris", "check_gltf_doc", "obj_references", "MTL_MAP_KEYS"]

# MTL statements naming a file (lower case); every map_* key counts too
MTL_MAP_KEYS = ("bump", "disp", "decal", "refl", "norm")
# MTL texture options and how many arguments follow each (the file name is what remains)
_MTL_OPTION_ARGS = {"-blendu": 1, "-blendv": 1, "-boost": 1, "-mm": 2, "-o": 3, "-s": 3, "-t": 3, "-texres": 1,
                    "-clamp": 1, "-bm": 1, "-imfchan": 1, "-type": 1, "-cc": 1}
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*:")
_DRIVE = re.compile(r"^[A-Za-z]:")
MAX_SCAN_BYTES = 1 << 30  # OBJ/MTL/PLY text scanned for references


def _candidates(ref: str) -> list:
    """The ways an importer may read ``ref``: as written, with backslashes as separators."""
    out = [ref]
    if "\\" in ref:
        out.append(ref.replace("\\", "/"))
    return out


def resolve_inside(folder: str, ref: str, source: str, what: str) -> Optional[str]:
    """The real path of ``ref`` (relative to ``folder``) when it is allowed, None when it is missing.

    Raises InputError(source, ...) for a URL scheme, an absolute path, a path outside ``folder``
    (``..``, symlinks) or something that is not a regular file.
    """
    root = os.path.realpath(folder)
    ref = str(ref)
    if "\0" in ref:
        raise InputError(source, f"{what} {ref!r}: refusing a path with a NUL byte")
    found = None
    for c in _candidates(ref.strip()):
        if _SCHEME.match(c) and not _DRIVE.match(c):
            raise InputError(source, f"{what}: refusing URI {ref!r} (only files inside the file's folder "
                                     "and data: URIs)")
        if c.startswith(("/", "\\")) or _DRIVE.match(c) or os.path.isabs(c):
            raise InputError(source, f"{what} {ref!r}: refusing an absolute path (only files inside the file's folder)")
        full = os.path.realpath(os.path.join(root, c))
        if os.path.commonpath([full, root]) != root:
            raise InputError(source, f"{what} {ref!r}: refusing a path that leaves the file's folder")
        if os.path.lexists(full) or os.path.lexists(os.path.join(root, c)):
            if not os.path.isfile(full):
                raise InputError(source, f"{what} {ref!r}: not a regular file")
            found = found or full
    return found


# ---------------------------------------------------------------------------------------------- glTF

def gltf_uris(doc) -> Iterator[tuple]:
    """(json path, uri) of every string ``uri`` anywhere in a glTF document."""
    stack = [("", doc)]
    while stack:
        where, node = stack.pop()
        if isinstance(node, dict):
            for k, v in node.items():
                p = f"{where}.{k}" if where else str(k)
                if k == "uri":
                    yield p, v
                elif isinstance(v, (dict, list)):
                    stack.append((p, v))
        elif isinstance(node, list):
            stack.extend((f"{where}[{i}]", v) for i, v in enumerate(node) if isinstance(v, (dict, list)))


def check_gltf_doc(doc, folder: str, source: str) -> None:
    """Refuse any uri of a glTF document that is not a data: URI or a file inside ``folder``."""
    for where, uri in gltf_uris(doc):
        if not isinstance(uri, str):
            raise InputError(source, f"{where}: uri is not a string")
        if uri.startswith("data:"):
            continue
        for c in dict.fromkeys([uri, urllib.parse.unquote(uri)]):
            resolve_inside(folder, c, source, f"{where}")


def _gltf_json(path: str) -> dict:
    with open(path, "rb") as fh:
        head = fh.read(20)
        if head[:4] == b"glTF":
            if len(head) < 20:
                raise InputError(path, "truncated GLB")
            n, kind = struct.unpack_from("<I4s", head, 12)
            if kind != b"JSON" or n > MAX_SCAN_BYTES:
                raise InputError(path, "GLB's first chunk is not a JSON chunk of a sane size")
            data = fh.read(n)
        else:
            data = head + fh.read(MAX_SCAN_BYTES)
    try:
        doc = json.loads(data.decode("utf-8-sig"))
    except (UnicodeDecodeError, ValueError) as e:
        raise InputError(path, f"bad JSON ({str(e).splitlines()[0][:120]})") from None
    if not isinstance(doc, dict):
        raise InputError(path, "bad JSON (top level is not an object)")
    return doc


# ---------------------------------------------------------------------------------------------- OBJ / MTL / PLY

def _lines(path: str) -> Iterator[str]:
    with open(path, "r", errors="replace") as fh:
        n = 0
        for line in fh:
            n += len(line)
            if n > MAX_SCAN_BYTES:
                raise InputError(path, f"larger than the {MAX_SCAN_BYTES >> 20} MiB limit for text mesh files")
            yield line


def _statement(line: str) -> tuple:
    s = line.strip()
    if not s or s.startswith("#"):
        return "", ""
    key, _, rest = s.partition(" ") if " " in s else s.partition("\t")
    return key.lower(), rest.strip()


def _strip_options(rest: str) -> str:
    toks = rest.split()
    i = 0
    while i < len(toks) and toks[i].lower() in _MTL_OPTION_ARGS:
        i += 1 + _MTL_OPTION_ARGS[toks[i].lower()]
    return " ".join(toks[i:])


def _refs(rest: str) -> list:
    """The whole rest of a statement and each of its words (importers differ on spaces in names)."""
    rest = rest.strip().strip('"')
    words = [w.strip('"') for w in rest.split()]
    return list(dict.fromkeys([rest] + words)) if rest else []


def obj_references(path: str, folder: Optional[str] = None) -> list:
    """(statement, file name) of every file an OBJ and its MTL files name; each checked to stay inside."""
    folder = folder or os.path.dirname(os.path.realpath(path))
    out = []
    for line in _lines(path):
        key, rest = _statement(line)
        if key in ("mtllib", "maplib", "call"):
            names = _refs(rest) if key != "call" else _refs(rest.split()[0] if rest else "")
            for name in names:
                out.append((key, name))
                lib = resolve_inside(folder, name, path, key)
                if lib is not None and key == "mtllib":
                    out += _mtl_references(lib, folder, path)
    return out


def _mtl_references(mtl: str, folder: str, source: str) -> list:
    out = []
    base = os.path.dirname(mtl)
    for line in _lines(mtl):
        key, rest = _statement(line)
        if key.startswith("map_") or key in MTL_MAP_KEYS:
            for name in _refs(_strip_options(rest)):
                out.append((key, name))
                resolve_inside(folder, name, source, f"{os.path.basename(mtl)}: {key}")
                if os.path.realpath(base) != folder:  # a texture relative to an MTL in a sub-folder
                    rel = os.path.relpath(os.path.join(base, name), folder) if not os.path.isabs(name) else name
                    resolve_inside(folder, rel, source, f"{os.path.basename(mtl)}: {key}")
    return out


def _ply_references(path: str, folder: str) -> None:
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    for raw in head.split(b"end_header")[0].splitlines():
        line = raw.decode("latin-1").strip()
        tok = line.split(None, 2)
        if len(tok) == 3 and tok[0] == "comment" and tok[1].lower() == "texturefile":
            for name in _refs(tok[2]):
                resolve_inside(folder, name, path, "comment TextureFile")


# ---------------------------------------------------------------------------------------------- entry point

def check_mesh_file(path) -> None:
    """Refuse a mesh file (glTF/GLB/OBJ/PLY; FBX always) naming any file outside its own folder."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "not a regular file" if os.path.exists(path) else "file not found")
    ext = os.path.splitext(path)[1].lower()
    # importers resolve names against the folder of the path as given; the engine against the real file's
    for folder in dict.fromkeys([os.path.realpath(os.path.dirname(os.path.abspath(path))),
                                 os.path.dirname(os.path.realpath(path))]):
        if ext in (".gltf", ".glb"):
            check_gltf_doc(_gltf_json(path), folder, path)
        elif ext == ".obj":
            obj_references(path, folder)
        elif ext == ".ply":
            _ply_references(path, folder)
    if ext == ".fbx":
        raise InputError(path, "FBX mesh input is refused (the paths it embeds cannot be checked); "
                               "convert it to .glb")
