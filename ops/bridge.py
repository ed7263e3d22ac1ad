"""The Blender bridge: the only engine-facing code that imports bpy.

Reads Blender data into engine records and writes records back as native Blender data,
with ``foreach_get``/``foreach_set`` and numpy (vertex-group weights are the exception:
bpy has no bulk accessor for them, so writes call ``VertexGroup.add`` once per distinct
weight per joint and reads walk ``MeshVertex.groups``).  The frame conversions are pure
functions in ``animamimic_addon.io.blender_math``.  Everything runs on the main thread.
Writers build into new datablocks first and remove them if anything fails, so a failed
call leaves the scene as it was; called from an operator, every write is undoable.
"""
from __future__ import annotations

import bpy
import numpy as np

from ..animamimic_addon import kinematics as kin
from ..animamimic_addon import records
from ..animamimic_addon.errors import InputError
from ..animamimic_addon.io import blender_math as bm

__all__ = ["mesh_from_object", "mesh_to_object", "rig_to_armature", "motion_to_action", "vertex_motion_to_shape_keys",
           "armature_to_rig", "action_to_motion", "camera_from_blender", "camera_to_blender",
           "keyframe_container", "write_keys", "armature_of", "deforming_armature"]

_LINEAR = 1  # Keyframe.interpolation enum value of 'LINEAR' for foreach_set


# ----------------------------------------------------------------------------- helpers

def _get(coll, attr: str, n: int, width: int = 1, dtype=np.float32) -> np.ndarray:
    """Bulk-read one attribute of a bpy collection into an (n, width) array."""
    buf = np.empty(n * width, dtype=dtype)
    if n:
        coll.foreach_get(attr, buf)
    return buf.reshape(n, width) if width > 1 else buf


def _mat(m) -> np.ndarray:
    return np.array(m, dtype=np.float64)


def _matrix(a: np.ndarray):
    """mathutils.Matrix from a (4, 4) numpy array (rows)."""
    from mathutils import Matrix

    return Matrix([[float(x) for x in row] for row in np.asarray(a)])


def _name(obj) -> str:
    return getattr(obj, "name", repr(obj))


def _require_mesh(obj, what: str = "object"):
    if obj is None:
        raise InputError(what, "nothing selected: select a mesh object")
    if getattr(obj, "type", None) != "MESH":
        raise InputError(f"{what} {_name(obj)!r}", f"is a {getattr(obj, 'type', type(obj).__name__)}, not a mesh")


def _require_armature(obj, what: str = "armature"):
    if obj is None or getattr(obj, "type", None) != "ARMATURE":
        raise InputError(f"{what} {_name(obj)!r}", "is not an armature object")


def _link_like(new_obj, like_obj):
    cols = list(like_obj.users_collection) if like_obj is not None else []
    col = cols[0] if cols else bpy.context.scene.collection
    col.objects.link(new_obj)


def _scene_fps(scene) -> float:
    return scene.render.fps / scene.render.fps_base


def armature_of(mesh_obj):
    """The armature object whose Armature modifier (enabled, vertex groups on) deforms mesh_obj, or None."""
    for m in mesh_obj.modifiers:
        if m.type == "ARMATURE" and m.object is not None and m.show_viewport:
            return m.object
    return None


def deforming_armature(mesh_obj):
    """(armature, kind) with kind 'MODIFIER' or 'BONE' (bone-parented rigid mesh), or (None, None)."""
    arm = armature_of(mesh_obj)
    if arm is not None:
        return arm, "MODIFIER"
    if mesh_obj.parent is not None and mesh_obj.parent.type == "ARMATURE" and mesh_obj.parent_type == "BONE":
        return mesh_obj.parent, "BONE"
    return None, None


def _update():
    bpy.context.view_layer.update()


# ----------------------------------------------------------------------------- mesh

def _principled(mat):
    if mat is None or mat.node_tree is None:
        return None
    if bpy.app.version < (5, 0, 0) and not mat.use_nodes:  # 5.0: always nodes, use_nodes deprecated
        return None
    for n in mat.node_tree.nodes:
        if n.type == "BSDF_PRINCIPLED":
            return n
    return None


def _image_feeding(socket):
    """First Image Texture node upstream of a node socket (breadth first), or None."""
    seen, todo = set(), [link.from_node for link in socket.links]
    while todo:
        node = todo.pop(0)
        if node.as_pointer() in seen:
            continue
        seen.add(node.as_pointer())
        if node.type == "TEX_IMAGE" and node.image is not None:
            return node.image
        for inp in node.inputs:
            todo.extend(link.from_node for link in inp.links)
    return None


def _image_pixels(img) -> np.ndarray | None:
    w, h = img.size
    if w == 0 or h == 0:
        return None
    c = img.channels
    px = np.empty(w * h * c, np.float32)
    img.pixels.foreach_get(px)
    px = px.reshape(h, w, c)[::-1]  # Blender stores the bottom row first; records want row 0 = top
    rgb = px[..., :3] if c >= 3 else np.repeat(px[..., :1], 3, axis=-1)
    if img.is_float and img.colorspace_settings.name.lower().startswith(("linear", "non-color")):
        rgb = bm.linear_to_srgb(rgb)
    return np.ascontiguousarray(np.clip(rgb, 0, 1), np.float32)


def _material_colours(materials) -> tuple[np.ndarray, np.ndarray | None]:
    """(M, 3) sRGB base-colour factor per material slot and the first base-colour texture's pixels."""
    cols, tex = [], None
    for mat in materials:
        bsdf = _principled(mat)
        if bsdf is not None:
            sock = bsdf.inputs["Base Color"]
            if sock.is_linked:
                img = _image_feeding(sock)
                if img is not None and tex is None:
                    tex = _image_pixels(img)
                cols.append((1.0, 1.0, 1.0) if img is not None else tuple(mat.diffuse_color[:3]))
            else:
                cols.append(tuple(sock.default_value[:3]))
        elif mat is not None:
            cols.append(tuple(mat.diffuse_color[:3]))
        else:
            cols.append((0.8, 0.8, 0.8))
    return bm.linear_to_srgb(np.array(cols, np.float64).reshape(-1, 3)), tex


def mesh_from_object(obj, depsgraph=None, rest: bool = False) -> records.Mesh:
    """records.Mesh of obj's evaluated mesh in world space (rest=True: its armature in rest position)."""
    _require_mesh(obj)
    arm = None
    if rest:
        arm, _ = deforming_armature(obj)
        if arm is not None:
            old_pos = arm.data.pose_position
            arm.data.pose_position = "REST"
            _update()
    try:
        dg = depsgraph if (depsgraph is not None and not rest) else bpy.context.evaluated_depsgraph_get()
        ev = obj.evaluated_get(dg)
        me = ev.to_mesh()
        try:
            return _mesh_record(obj, ev, me)
        finally:
            ev.to_mesh_clear()
    finally:
        if arm is not None:
            arm.data.pose_position = old_pos
            _update()


def _mesh_record(obj, ev, me) -> records.Mesh:
    me.calc_loop_triangles()
    nt, nv, nl = len(me.loop_triangles), len(me.vertices), len(me.loops)
    if nt == 0:
        raise InputError(f"mesh {obj.name!r}", "has no faces")
    M = _mat(ev.matrix_world)
    co = _get(me.vertices, "co", nv, 3)
    verts = bm.transform_points(M, co)
    if not np.isfinite(verts).all():
        raise InputError(f"mesh {obj.name!r}", "has non-finite vertex coordinates")
    tri = _get(me.loop_triangles, "vertices", nt, 3, np.int64)
    tri_loops = _get(me.loop_triangles, "loops", nt, 3, np.int64)
    mat_idx = _get(me.loop_triangles, "material_index", nt, 1, np.int64)
    if np.linalg.det(M[:3, :3]) < 0:  # mirrored object: keep outward winding in world space
        tri, tri_loops = tri[:, ::-1].copy(), tri_loops[:, ::-1].copy()
    normals = bm.transform_normals(M, _get(me.vertex_normals, "vector", nv, 3))
    uv = None
    if me.uv_layers.active is not None:
        uv_loops = _get(me.uv_layers.active.uv, "vector", nl, 2)
        uv = uv_loops[tri_loops]
    materials = list(me.materials)
    color, texture = None, None
    if materials:
        mat_cols, texture = _material_colours(materials)
        color = np.repeat(mat_cols[np.clip(mat_idx, 0, len(materials) - 1)][:, None, :], 3, axis=1)
    ca = me.color_attributes.active_color if len(me.color_attributes) else None
    if ca is not None and ca.domain in ("POINT", "CORNER"):
        n = nv if ca.domain == "POINT" else nl
        c = _get(ca.data, "color_srgb", n, 4)[:, :3]
        corner = c[tri] if ca.domain == "POINT" else c[tri_loops]
        color = corner if color is None else color * corner
    edges = _get(me.edges, "vertices", len(me.edges), 2, np.int64)
    parts = bm.connected_components(nv, edges)
    return records.Mesh(verts, tri, normals=normals, uv=uv, texture=texture, color=color, part_ids=parts,
                        name=obj.name)


def mesh_to_object(mesh: records.Mesh, name: str | None = None, collection=None):
    """A new mesh object (at the world origin) holding mesh's triangles, per-corner UVs and colours."""
    V, F = mesh.n_vertices, mesh.n_faces
    if F == 0:
        raise InputError(f"mesh {mesh.name!r}", "has no faces")
    if not np.isfinite(mesh.vertices).all() or mesh.faces.min(initial=0) < 0 or mesh.faces.max(initial=0) >= V:
        raise InputError(f"mesh {mesh.name!r}", "has non-finite vertices or face indices out of range")
    name = name or mesh.name
    me = bpy.data.meshes.new(name)
    try:
        me.vertices.add(V)
        me.vertices.foreach_set("co", mesh.vertices.astype(np.float32).ravel())
        me.loops.add(3 * F)
        me.loops.foreach_set("vertex_index", mesh.faces.astype(np.int32).ravel())
        me.polygons.add(F)
        me.polygons.foreach_set("loop_start", np.arange(0, 3 * F, 3, dtype=np.int32))
        me.polygons.foreach_set("loop_total", np.full(F, 3, np.int32))
        if mesh.uv is not None:
            me.uv_layers.new(name="UVMap").uv.foreach_set("vector", mesh.uv.astype(np.float32).ravel())
        if mesh.color is not None:
            ca = me.color_attributes.new("Color", "FLOAT_COLOR", "CORNER")
            rgba = np.concatenate([mesh.color.reshape(-1, 3), np.ones((3 * F, 1), np.float32)], 1)
            ca.data.foreach_set("color_srgb", rgba.astype(np.float32).ravel())
        me.update(calc_edges=True)
        me.validate(verbose=False)  # drops degenerate/duplicate faces; vertices (and so skin weights) stay
        obj = bpy.data.objects.new(name, me)
    except BaseException:
        bpy.data.meshes.remove(me)
        raise
    (collection or bpy.context.scene.collection).objects.link(obj)
    return obj


# ----------------------------------------------------------------------------- armature / rig

def _bone_order(bones) -> list:
    """Bones in topological order (parents first), stable w.r.t. Blender's order."""
    order, placed = [], set()
    pending = list(bones)
    while pending:
        rest = []
        for b in pending:
            if b.parent is None or b.parent.name in placed:
                order.append(b)
                placed.add(b.name)
            else:
                rest.append(b)
        if len(rest) == len(pending):
            raise InputError("armature", "bone hierarchy has a cycle")
        pending = rest
    return order


def _bone_world(arm_obj, names) -> np.ndarray:
    """(J, 4, 4) world rest matrices A @ Bone.matrix_local of the named bones."""
    bones = arm_obj.data.bones
    missing = [n for n in names if n not in bones]
    if missing:
        raise InputError(f"armature {arm_obj.name!r}", f"has no bone named {missing[0]!r}")
    B = _get(bones, "matrix_local", len(bones), 16, np.float32).reshape(-1, 4, 4).transpose(0, 2, 1)
    idx = np.array([bones.find(n) for n in names])
    return _mat(arm_obj.matrix_world)[None] @ B[idx].astype(np.float64)


def _vertex_group_weights(mesh_obj, group_to_joint: np.ndarray):
    """Dense (V, J) weights of the vertex groups mapped to joints (-1 = ignored group)."""
    me = mesh_obj.data
    V, J = len(me.vertices), int(group_to_joint.max(initial=-1)) + 1
    vi, gi, wi = [], [], []
    # bpy has no bulk accessor for vertex-group weights: walk MeshVertex.groups once.
    for v in me.vertices:
        for g in v.groups:
            vi.append(v.index)
            gi.append(g.group)
            wi.append(g.weight)
    W = np.zeros((V, max(J, 1)), np.float64)
    if vi:
        vi, gi, wi = np.array(vi), np.array(gi), np.array(wi, np.float64)
        j = group_to_joint[gi]
        ok = (j >= 0) & np.isfinite(wi) & (wi > 0)
        np.add.at(W, (vi[ok], j[ok]), wi[ok])
    return W


def _top_k(W: np.ndarray, k: int | None):
    """Top-k (index, weight) rows, renormalised, from dense (V, J) weights; rows with no weight go to joint 0."""
    V, J = W.shape
    nnz = int((W > 0).sum(1).max(initial=0))
    k = max(1, min(J, nnz if k is None else k))
    idx = np.argsort(-W, axis=1, kind="stable")[:, :k]
    w = np.take_along_axis(W, idx, axis=1)
    s = w.sum(1, keepdims=True)
    empty = s[:, 0] <= 0
    w = np.where(s > 0, w / np.where(s > 0, s, 1), 0.0)
    w[empty, 0], idx[empty] = 1.0, 0
    return idx.astype(np.int64), w.astype(np.float32), np.nonzero(empty)[0]


def armature_to_rig(arm_obj, mesh_obj=None, max_influences: int | None = None) -> records.Rig:
    """records.Rig of an existing armature (rest = orthonormalised bone world rest), skinned to mesh_obj.

    Skin weights come from the vertex groups read by mesh_obj's Armature modifier (deform
    bones only, normalised like Blender does), or weight 1 on the parent bone of a
    bone-parented rigid mesh.  ``max_influences=None`` keeps every influence (exact).
    Vertices with no weight at all (Blender leaves them undeformed) are put on joint 0 and
    listed in ``meta['unweighted']``.
    """
    _require_armature(arm_obj)
    order = _bone_order(arm_obj.data.bones)
    names = [b.name for b in order]
    pos = {n: i for i, n in enumerate(names)}
    parents = np.array([pos[b.parent.name] if b.parent else -1 for b in order], np.int64)
    W = _bone_world(arm_obj, names)
    E = bm.orthonormalize(W)
    A = _mat(arm_obj.matrix_world)
    tails = bm.transform_points(A, np.array([b.tail_local for b in order], np.float64))
    meta = {"source": "blender", "armature": arm_obj.name, "unweighted": np.zeros(0, np.int64),
            "connected": [b.name for b in order if b.use_connect]}
    odd = [b.name for b in order if not b.use_inherit_rotation or b.inherit_scale != "FULL"
           or not b.use_local_location]
    if odd:
        meta["warning"] = f"bones with non-default inherit/local-location flags: {odd[:5]}"
    if mesh_obj is None:
        idx, w = np.zeros((0, 1), np.int64), np.zeros((0, 1), np.float32)
    else:
        _require_mesh(mesh_obj, "mesh")
        V = len(mesh_obj.data.vertices)
        arm, kind = deforming_armature(mesh_obj)
        if arm is None or arm != arm_obj:
            raise InputError(f"mesh {mesh_obj.name!r}", f"is not deformed by armature {arm_obj.name!r}")
        if kind == "BONE":
            idx = np.full((V, 1), pos[mesh_obj.parent_bone], np.int64)
            w = np.ones((V, 1), np.float32)
        else:
            mod = next(m for m in mesh_obj.modifiers if m.type == "ARMATURE" and m.object == arm_obj)
            if mod.use_deform_preserve_volume or mod.use_bone_envelopes or not mod.use_vertex_groups:
                meta["warning"] = "Armature modifier uses envelopes or preserve volume: linear blend differs"
            deform = {b.name for b in order if b.use_deform}
            g2j = np.array([pos[g.name] if g.name in deform else -1 for g in mesh_obj.vertex_groups] or [-1],
                           np.int64)
            dense = _vertex_group_weights(mesh_obj, g2j)
            dense = np.pad(dense, ((0, 0), (0, len(names) - dense.shape[1])))
            idx, w, empty = _top_k(dense, max_influences)
            meta["unweighted"] = empty
    return records.Rig(names, parents, E.astype(np.float32), idx, w, tails=tails, meta=meta)


def _rig_matrix_check(rig):
    try:
        rig.validate()
    except ValueError as e:
        raise InputError("rig", str(e)) from None
    if not np.isfinite(rig.rest).all():
        raise InputError("rig", "rest frames are not finite")


def _bone_geometry(rig: records.Rig, mesh_obj, V: int):
    """(heads, tails, rolls) of the bones: the rig's tails where long enough, else ones pointing to the children."""
    rest = rig.rest.astype(np.float64)
    heads = rest[:, :3, 3]
    diag = float(np.linalg.norm(np.ptp(np.vstack([heads, bm.transform_points(
        _mat(mesh_obj.matrix_world), _get(mesh_obj.data.vertices, "co", V, 3))]), axis=0))) or 1.0
    min_len = 1e-3 * diag
    tails = None if rig.tails is None else rig.tails.astype(np.float64)
    if tails is None or not np.isfinite(tails).all() or (np.linalg.norm(tails - heads, axis=1) < min_len).any():
        auto = bm.default_tails(rest, rig.parents, min_len)
        if tails is None or not np.isfinite(tails).all():
            tails = auto
        else:
            short = np.linalg.norm(tails - heads, axis=1) < min_len
            tails = np.where(short[:, None], auto, tails)
    rolls = bm.roll_for_z(heads, tails, bm.pick_z_axis(rest, tails - heads))
    return heads, tails, rolls


def _edit_bones(arm_data, rig: records.Rig, heads, tails, rolls) -> None:
    """The rig's joints as edit bones (the Armature in edit mode), parented as in the rig."""
    ebs = []
    for j, n in enumerate(rig.names):  # loop over joints
        eb = arm_data.edit_bones.new(n)
        eb.head, eb.tail, eb.roll = heads[j].tolist(), tails[j].tolist(), float(rolls[j])
        eb.use_connect = False
        if rig.parents[j] >= 0:
            eb.parent = ebs[rig.parents[j]]
        ebs.append(eb)


def _add_vertex_groups(mesh_obj, rig: records.Rig, V: int, created: list) -> None:
    """One vertex group a joint under a temporary name (``~am~j``), appended to ``created`` as it is made."""
    J = rig.n_joints
    key = (np.arange(V)[:, None] * J + rig.skin_index).ravel()
    wv = rig.skin_weight.astype(np.float64).ravel()
    keep = wv > 0
    uk, inv = np.unique(key[keep], return_inverse=True)
    wsum = np.bincount(inv, weights=wv[keep])
    vid, jid = uk // J, uk % J
    for j in range(J):  # loop over joints; one add() per distinct weight
        vg = mesh_obj.vertex_groups.new(name=f"~am~{j}")
        created.append(vg)
        sel = jid == j
        if not sel.any():
            continue
        v_j, w_j = vid[sel], wsum[sel].astype(np.float32)
        o = np.argsort(w_j, kind="stable")
        v_j, w_j = v_j[o], w_j[o]
        uw, start = np.unique(w_j, return_index=True)
        ends = np.append(start[1:], len(w_j))
        for u, s0, s1 in zip(uw.tolist(), start.tolist(), ends.tolist()):
            vg.add(v_j[s0:s1].tolist(), float(u), "REPLACE")


def _commit_armature(mesh_obj, arm_obj, mod, rig: records.Rig, groups: list) -> None:
    """Only renames, removals and plain assignments: the groups take the joints' names (replacing older ones),
    other Armature modifiers are switched off, the mesh is parented to the Armature where it stands."""
    for n in rig.names:
        old = mesh_obj.vertex_groups.get(n)
        if old is not None:
            mesh_obj.vertex_groups.remove(old)
    for vg, n in zip(groups, rig.names):
        vg.name = n
    for m in mesh_obj.modifiers:
        if m.type == "ARMATURE" and m != mod:
            m.show_viewport = m.show_render = False
    mw = mesh_obj.matrix_world.copy()
    mesh_obj.parent = arm_obj
    mesh_obj.parent_type = "OBJECT"
    mesh_obj.matrix_parent_inverse = arm_obj.matrix_world.inverted()
    mesh_obj.matrix_world = mw


def rig_to_armature(rig: records.Rig, mesh_obj, name: str = "AnimaMimicRig"):
    """A new Armature object for rig, deforming mesh_obj (vertex groups + Armature modifier, parented).

    The armature object sits at the world origin, so armature space is world space and
    the engine's world-space rig needs no conversion; the Armature modifier maps the
    mesh's object-local vertices through the mesh's world matrix, which is kept.  Other
    Armature modifiers on the mesh are switched off.  Vertex groups named like joints are
    replaced.  On failure nothing is left behind.
    """
    _require_mesh(mesh_obj, "mesh")
    _rig_matrix_check(rig)
    if bpy.context.object is not None and bpy.context.object.mode != "OBJECT":
        bpy.ops.object.mode_set(mode="OBJECT")  # flush edit-mode changes before reading the mesh
    V = len(mesh_obj.data.vertices)
    if rig.skin_index.shape[0] != V:
        raise InputError("rig", f"weights cover {rig.skin_index.shape[0]} vertices, mesh {mesh_obj.name!r} "
                                f"has {V}")
    heads, tails, rolls = _bone_geometry(rig, mesh_obj, V)

    created_groups, arm_obj, arm_data = [], None, None
    ctx = bpy.context
    prev_active = ctx.view_layer.objects.active
    try:
        arm_data = bpy.data.armatures.new(name)
        arm_obj = bpy.data.objects.new(name, arm_data)
        _link_like(arm_obj, mesh_obj)
        ctx.view_layer.objects.active = arm_obj
        bpy.ops.object.mode_set(mode="EDIT")
        _edit_bones(arm_data, rig, heads, tails, rolls)
        bpy.ops.object.mode_set(mode="OBJECT")
        # Blender stores bones depth-first, not in creation order: compare names as sets
        if sorted(b.name for b in arm_data.bones) != sorted(rig.names):
            raise InputError("rig", "joint names were changed by Blender (too long or invalid)")
        for pb in arm_obj.pose.bones:
            pb.rotation_mode = "QUATERNION"
        # vertex groups, under temporary names until everything else succeeded
        _add_vertex_groups(mesh_obj, rig, V, created_groups)
        mod = mesh_obj.modifiers.new(name=name, type="ARMATURE")
        mod.object = arm_obj
        mod.use_vertex_groups, mod.use_bone_envelopes = True, False
    except BaseException:
        for vg in created_groups:
            mesh_obj.vertex_groups.remove(vg)
        if arm_obj is not None:
            if arm_obj.mode != "OBJECT":
                bpy.ops.object.mode_set(mode="OBJECT")
            bpy.data.objects.remove(arm_obj)
        if arm_data is not None:
            bpy.data.armatures.remove(arm_data)
        ctx.view_layer.objects.active = prev_active
        raise
    _commit_armature(mesh_obj, arm_obj, mod, rig, created_groups)
    ctx.view_layer.objects.active = prev_active if prev_active is not None else arm_obj
    _update()
    return arm_obj


# ----------------------------------------------------------------------------- actions

def keyframe_container(owner, action):
    """Version-portable fcurve factory ``new(data_path, index, group) -> FCurve`` for owner's action.

    4.4+ (slotted actions): the channelbag of a slot for owner, which is always assigned;
    4.2/4.3: the legacy action, assigned after its fcurves exist.
    """
    ad = owner.animation_data or owner.animation_data_create()
    if hasattr(action, "slots"):
        ad.action = action
        slot = ad.action_slot
        if slot is None:
            slot = action.slots.new(id_type=owner.id_type, name=owner.name)
            ad.action_slot = slot
        layer = action.layers[0] if len(action.layers) else action.layers.new("Layer")
        strip = layer.strips[0] if len(layer.strips) else layer.strips.new(type="KEYFRAME")
        bag = strip.channelbag(slot, ensure=True)

        def new(path, index, group):
            fc = bag.fcurves.find(path, index=index) or bag.fcurves.new(path, index=index)
            grp = bag.groups.get(group) or bag.groups.new(group)
            fc.group = grp
            return fc

        def finish():
            if ad.action_slot is None:
                ad.action_slot = slot
        return new, finish

    def new_legacy(path, index, group):
        fc = action.fcurves.find(path, index=index)
        return fc or action.fcurves.new(path, index=index, action_group=group)

    def finish_legacy():
        action.id_root = owner.id_type
        ad.action = action
    return new_legacy, finish_legacy


def write_keys(fc, frames: np.ndarray, values: np.ndarray):
    """Bulk-write linear keyframes (frames, values) into an empty fcurve."""
    n = len(frames)
    fc.keyframe_points.add(n)
    co = np.empty(2 * n, np.float32)
    co[0::2], co[1::2] = frames, values
    fc.keyframe_points.foreach_set("co", co)
    fc.keyframe_points.foreach_set("interpolation", np.full(n, _LINEAR, np.int32))
    fc.update()


def _motion_joint_order(rig, motion) -> np.ndarray:
    if motion.rotations.ndim != 4 or motion.rotations.shape[2:] != (3, 3):
        raise InputError("motion", f"rotations have shape {motion.rotations.shape}, expected (T, J, 3, 3)")
    if motion.n_frames < 1:
        raise InputError("motion", "has no frames")
    if motion.names is None:
        if motion.rotations.shape[1] != rig.n_joints:
            raise InputError("motion", f"has {motion.rotations.shape[1]} joints, rig has {rig.n_joints}")
        return np.arange(rig.n_joints)
    pos = {n: i for i, n in enumerate(motion.names)}
    missing = [n for n in rig.names if n not in pos]
    if missing:
        raise InputError("motion", f"has no channel for joint {missing[0]!r}")
    return np.array([pos[n] for n in rig.names])


def motion_to_action(rig: records.Rig, motion: records.Motion, arm_obj, name: str = "AnimaMimic",
                     frame_start: float = 1, fps: float | None = None):
    """A new Action on arm_obj with quaternion/location/scale keys reproducing the engine motion.

    Key t lands on frame ``frame_start + t * step`` with ``step = fps / motion.fps`` (fps =
    the scene's, or None for one key per frame).  Works with legacy (4.2) and slotted
    (4.4+) actions.  On failure the new action is removed and the old one re-assigned.
    """
    _require_armature(arm_obj)
    order = _motion_joint_order(rig, motion)
    R = motion.rotations[:, order].astype(np.float64)
    t = motion.translations[:, order].astype(np.float64)
    if not (np.isfinite(R).all() and np.isfinite(t).all()):
        raise InputError("motion", "has non-finite rotations or translations")
    W = _bone_world(arm_obj, rig.names)
    D = bm.rest_offset(W, rig.rest.astype(np.float64))
    X = bm.basis_from_motion(R, t, D)
    loc, quat, scale = bm.decompose(X)
    quat = kin.quaternion_continuity(quat)
    T = motion.n_frames
    step = 1.0 if fps is None else float(fps) / float(motion.fps)
    frames = frame_start + np.arange(T) * step

    ad = arm_obj.animation_data
    old_action = ad.action if ad else None
    old_slot = getattr(ad, "action_slot", None) if ad else None
    old_modes = {pb.name: pb.rotation_mode for pb in arm_obj.pose.bones}
    action = bpy.data.actions.new(name)
    try:
        new, finish = keyframe_container(arm_obj, action)
        for j, n in enumerate(rig.names):  # loop over joints and channels, keys are bulk
            pb = arm_obj.pose.bones[n]
            pb.rotation_mode = "QUATERNION"
            base = f'pose.bones["{bpy.utils.escape_identifier(n)}"]'
            for path, vals in (("location", loc), ("rotation_quaternion", quat), ("scale", scale)):
                for i in range(vals.shape[-1]):
                    write_keys(new(f"{base}.{path}", i, n), frames, vals[:, j, i])
        finish()
        action.use_fake_user = False
    except BaseException:
        if arm_obj.animation_data:
            arm_obj.animation_data.action = old_action
            if old_slot is not None and hasattr(arm_obj.animation_data, "action_slot"):
                arm_obj.animation_data.action_slot = old_slot
        for pb in arm_obj.pose.bones:
            pb.rotation_mode = old_modes.get(pb.name, pb.rotation_mode)
        bpy.data.actions.remove(action)
        raise
    return action


def _assign_action(arm_obj, action):
    ad = arm_obj.animation_data or arm_obj.animation_data_create()
    ad.action = action
    if hasattr(ad, "action_slot") and ad.action_slot is None and len(action.slots):
        suitable = [s for s in action.slots if s.target_id_type in ("OBJECT", "UNSPECIFIED")]
        ad.action_slot = (suitable or list(action.slots))[0]


def sample_pose(arm_obj, action, frames: np.ndarray, scene=None) -> np.ndarray:
    """(T, J, 4, 4) pose-bone matrix_basis of action on arm_obj at (fractional) scene frames, bones in
    Blender's order; NLA is switched off while sampling and everything is restored after."""
    scene = scene or bpy.context.scene
    ad = arm_obj.animation_data or arm_obj.animation_data_create()
    saved = (ad.action, getattr(ad, "action_slot", None), ad.use_nla, ad.action_influence,
             scene.frame_current, scene.frame_subframe)
    try:
        _assign_action(arm_obj, action)
        ad.use_nla, ad.action_influence = False, 1.0
        nb = len(arm_obj.pose.bones)
        out = np.empty((len(frames), nb, 4, 4))
        for i, f in enumerate(np.asarray(frames, np.float64)):  # loop over frames
            fi = int(np.floor(f))
            scene.frame_set(fi, subframe=float(f - fi))
            ev = arm_obj.evaluated_get(bpy.context.evaluated_depsgraph_get())
            out[i] = _get(ev.pose.bones, "matrix_basis", nb, 16).reshape(nb, 4, 4).transpose(0, 2, 1)
        return out
    finally:
        ad.action = saved[0]
        if saved[1] is not None:
            ad.action_slot = saved[1]
        ad.use_nla, ad.action_influence = saved[2], saved[3]
        scene.frame_set(saved[4], subframe=saved[5])


def action_frames(action, fps: float, frame_range=None, scene=None) -> np.ndarray:
    """Scene frames at which to sample action at fps over frame_range (inclusive; default the action's)."""
    scene = scene or bpy.context.scene
    f0, f1 = (tuple(action.frame_range) if frame_range is None else frame_range)
    if not (fps > 0) or not np.isfinite(fps):
        raise InputError("fps", f"must be a positive number, got {fps!r}")
    if f1 < f0:
        raise InputError("frame range", f"end {f1} is before start {f0}")
    step = _scene_fps(scene) / float(fps)
    n = int(np.floor((f1 - f0) / step + 1e-6)) + 1
    return f0 + np.arange(n) * step


def action_to_motion(arm_obj, action, fps: float | None = None, frame_range=None, rig=None,
                     scene=None) -> records.Motion:
    """records.Motion of action played on arm_obj, sampled at fps (default the scene's) over frame_range.

    Joint order and rest frames are those of ``armature_to_rig(arm_obj)`` (or of ``rig``).
    Pose location is ignored on connected bones, as Blender does.
    """
    _require_armature(arm_obj)
    if action is None:
        raise InputError(f"armature {arm_obj.name!r}", "has no action")
    scene = scene or bpy.context.scene
    fps = _scene_fps(scene) if fps is None else fps
    rig = rig or armature_to_rig(arm_obj)
    frames = action_frames(action, fps, frame_range, scene)
    X_all = sample_pose(arm_obj, action, frames, scene)
    bones = arm_obj.data.bones
    idx = np.array([bones.find(n) for n in rig.names])
    X = X_all[:, idx]
    connected = np.array([bones[n].use_connect for n in rig.names])
    X[:, connected, :3, 3] = 0.0
    D = bm.rest_offset(_bone_world(arm_obj, rig.names), rig.rest.astype(np.float64))
    R, t = bm.motion_from_basis(X, D)
    return records.Motion(float(fps), R, t, names=list(rig.names), name=action.name)


# ----------------------------------------------------------------------------- shape-key cache

def _posed_skinning(arm_obj, rig, dg) -> np.ndarray:
    """(J, 4, 4) world skinning matrices A @ P @ inv(B) @ inv(A) of the evaluated pose, in rig order."""
    ev = arm_obj.evaluated_get(dg)
    nb = len(ev.pose.bones)
    P = _get(ev.pose.bones, "matrix", nb, 16).reshape(nb, 4, 4).transpose(0, 2, 1).astype(np.float64)
    B = _get(arm_obj.data.bones, "matrix_local", nb, 16).reshape(nb, 4, 4).transpose(0, 2, 1).astype(np.float64)
    idx = np.array([arm_obj.data.bones.find(n) for n in rig.names])
    A = _mat(ev.matrix_world)
    return A[None] @ P[idx] @ np.linalg.inv(B[idx]) @ np.linalg.inv(A)[None]


def _shape_offsets(mesh_obj, P: np.ndarray, frames: np.ndarray, basis_local: np.ndarray, arm, rig, scene):
    """(T, V, 3) offsets in mesh-local rest space that put the evaluated mesh on ``P``, one frame at a time on
    Blender's own evaluated pose: through the inverse skinning when ``rig`` is given, else the world matrix."""
    T, V = len(frames), len(basis_local)
    offsets = np.empty((T, V, 3), np.float32)
    saved_frame = (scene.frame_current, scene.frame_subframe)
    try:
        for i, f in enumerate(frames):  # loop over frames
            scene.frame_set(int(f))
            dg = bpy.context.evaluated_depsgraph_get()
            Mw = _mat(mesh_obj.evaluated_get(dg).matrix_world)
            if rig is not None:
                # final world position of a deformed vertex: A P inv(B) inv(A) @ Mobj @ x_local = S_v @ x_world
                S = _posed_skinning(arm, rig, dg)
                Mobj = Mw
                Av, deformed = bm.blend_skinning(bm.transform_points(Mobj, basis_local), S, rig.skin_index,
                                                 rig.skin_weight)
                un = rig.meta.get("unweighted", np.zeros(0, np.int64))
                if len(un):
                    Av[un] = np.eye(3)
                    deformed[un] = bm.transform_points(Mobj, basis_local[un])
                d_world = np.linalg.solve(Av, (P[i] - deformed)[..., None])[..., 0]
                offsets[i] = d_world @ np.linalg.inv(Mobj[:3, :3]).T
            else:
                offsets[i] = bm.transform_points(np.linalg.inv(Mw), P[i]) - basis_local
    finally:
        scene.frame_set(saved_frame[0], subframe=saved_frame[1])
    return offsets


def _commit_shape_keys(mesh_obj, key, new_blocks: list, name: str, mode: str) -> list:
    """Drop the previous cache, rename the new keys (the fcurve paths follow the rename); in 'replace' mode the
    Armature modifiers are switched off.  Returns the new names."""
    prefix = f"{name}_"
    for kb in list(key.key_blocks):
        if kb.name.startswith(prefix) and kb not in new_blocks:
            mesh_obj.shape_key_remove(kb)
    out = []
    for i, kb in enumerate(new_blocks):
        kb.name = f"{prefix}{i:04d}"
        out.append(kb.name)
    if mode == "replace":
        for m in mesh_obj.modifiers:
            if m.type == "ARMATURE":
                m.show_viewport = m.show_render = False
    return out


def vertex_motion_to_shape_keys(mesh_obj, vmotion: records.VertexMotion, name: str = "AnimaMimicCache",
                                frame_start: float = 1, mode: str = "add", scene=None) -> list:
    """Write vmotion (world positions per frame) as one shape key per frame, keyed 0/1/0, on mesh_obj.

    Keys are relative to Basis; key t is 1 on frame ``frame_start + t`` and 0 on its
    neighbours inside the clip, so exactly one is active on each whole frame (linear blends
    between) and the cache's keyframes span the clip's frames exactly.
    ``mode='add'`` plays on top of the Armature modifier: shape keys act before the
    modifier, which maps a rest offset d to ``A_v d`` (A_v = the vertex's blended skinning
    matrix at that frame), so each key stores ``inv(A_v) (target - deformed)`` with
    ``deformed = A_v basis + b_v`` from Blender's evaluated pose and the mesh's weights.
    ``mode='replace'`` stores the targets directly and switches the Armature modifier off.
    Meshes without an Armature modifier (static, object-animated or bone-parented) store
    ``inv(matrix_world(t)) target - basis``, the same in both modes.
    Any previous keys named ``<name>_*`` are replaced; the Key's action is replaced.
    Returns the new ShapeKey names.
    """
    _require_mesh(mesh_obj, "mesh")
    if mode not in ("add", "replace"):
        raise InputError("mode", f"must be 'add' or 'replace', got {mode!r}")
    me = mesh_obj.data
    V, T = len(me.vertices), vmotion.n_frames
    P = vmotion.positions
    if P.ndim != 3 or P.shape[1:] != (V, 3):
        raise InputError("vertex motion", f"has shape {P.shape}, mesh {mesh_obj.name!r} needs (T, {V}, 3)")
    if T < 1 or not np.isfinite(P).all():
        raise InputError("vertex motion", "is empty or has non-finite positions")
    scene = scene or bpy.context.scene
    frames = frame_start + np.arange(T, dtype=np.float64)
    basis_local = _get(me.vertices, "co", V, 3).astype(np.float64)
    if me.shape_keys is not None and len(me.shape_keys.key_blocks):
        basis_local = _get(me.shape_keys.key_blocks[0].data, "co", V, 3).astype(np.float64)
    arm, kind = deforming_armature(mesh_obj)
    # a bone-parented rigid mesh moves through its own world matrix, which the generic path below handles
    rig = armature_to_rig(arm, mesh_obj) if (kind == "MODIFIER" and mode == "add") else None

    offsets = _shape_offsets(mesh_obj, P, frames, basis_local, arm, rig, scene)
    if not np.isfinite(offsets).all():
        raise InputError("vertex motion", "cannot be expressed on this armature (singular skinning)")

    key = me.shape_keys
    old_action = key.animation_data.action if (key is not None and key.animation_data) else None
    added_basis = key is None
    new_blocks, action = [], None
    try:
        if added_basis:
            mesh_obj.shape_key_add(name="Basis", from_mix=False)
            key = me.shape_keys
        key.use_relative = True
        basis_name = key.key_blocks[0].name
        for i in range(T):  # loop over frames
            kb = mesh_obj.shape_key_add(name=f"~am~{name}_{i:04d}", from_mix=False)
            kb.relative_key = key.key_blocks[basis_name]
            kb.slider_min, kb.slider_max, kb.value = 0.0, 1.0, 0.0
            kb.data.foreach_set("co", (basis_local + offsets[i]).astype(np.float32).ravel())
            new_blocks.append(kb)
        action = bpy.data.actions.new(f"{name}Action")
        new, finish = keyframe_container(key, action)
        for i, kb in enumerate(new_blocks):
            # 0 / 1 / 0 around its frame, but no key outside the clip (the cache spans exactly its frames)
            kf, kv = np.array([frames[i] - 1, frames[i], frames[i] + 1]), np.array([0.0, 1.0, 0.0])
            inside = slice(0 if i > 0 else 1, 3 if i < T - 1 else 2)
            write_keys(new(f'key_blocks["{bpy.utils.escape_identifier(kb.name)}"].value', 0, name),
                       kf[inside], kv[inside])
        finish()
    except BaseException:
        if action is not None:
            if key.animation_data:
                key.animation_data.action = old_action
            bpy.data.actions.remove(action)
        for kb in reversed(new_blocks):
            mesh_obj.shape_key_remove(kb)
        if added_basis and me.shape_keys is not None:
            mesh_obj.shape_key_clear()
        raise
    out = _commit_shape_keys(mesh_obj, key, new_blocks, name, mode)
    _update()
    return out


# ----------------------------------------------------------------------------- cameras

def camera_from_blender(cam_obj, scene=None) -> records.Camera:
    """records.Camera (OpenCV convention) of a Blender perspective camera at the scene's current frame."""
    scene = scene or bpy.context.scene
    if cam_obj is None or cam_obj.type != "CAMERA":
        raise InputError(f"camera {_name(cam_obj)!r}", "is not a camera object")
    cd = cam_obj.data
    if cd.type != "PERSP":
        raise InputError(f"camera {cam_obj.name!r}", f"is {cd.type}, only perspective cameras are supported")
    r = scene.render
    w = int(round(r.resolution_x * r.resolution_percentage / 100))
    h = int(round(r.resolution_y * r.resolution_percentage / 100))
    return records.Camera.from_blender(_mat(cam_obj.matrix_world), cd.lens, cd.sensor_width, cd.sensor_height,
                                       cd.sensor_fit, cd.shift_x, cd.shift_y, cd.clip_start, cd.clip_end, w, h,
                                       r.pixel_aspect_x / r.pixel_aspect_y)


def camera_to_blender(cam: records.Camera, name: str = "AnimaMimicCamera", scene=None):
    """A new Blender camera object matching cam, linked to the scene; sets the scene's resolution and pixel aspect."""
    scene = scene or bpy.context.scene
    if not (np.isfinite(cam.K).all() and np.isfinite(cam.world_to_cam).all()) or cam.width < 1 or cam.height < 1:
        raise InputError("camera", "has non-finite intrinsics/extrinsics or an empty image size")
    s = cam.to_blender()
    data = bpy.data.cameras.new(name)
    try:
        data.type, data.lens = "PERSP", s["lens_mm"]
        data.sensor_width, data.sensor_height, data.sensor_fit = s["sensor_width"], s["sensor_height"], s["sensor_fit"]
        data.shift_x, data.shift_y = s["shift_x"], s["shift_y"]
        data.clip_start, data.clip_end = s["clip_start"], s["clip_end"]
        obj = bpy.data.objects.new(name, data)
    except BaseException:
        bpy.data.cameras.remove(data)
        raise
    obj.matrix_world = _matrix(np.array(s["matrix_world"]))
    scene.collection.objects.link(obj)
    r = scene.render
    r.resolution_x, r.resolution_y, r.resolution_percentage = s["res_x"], s["res_y"], 100
    pa = float(s["pixel_aspect"])
    r.pixel_aspect_x, r.pixel_aspect_y = (pa, 1.0) if pa >= 1 else (1.0, 1.0 / pa)
    return obj
