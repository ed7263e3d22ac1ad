"""Heuristic rigger on procedural creatures and bad input."""
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

sys.path.insert(0, str(Path(__file__).parent))
import creature  # noqa: E402

from animamimic_addon.errors import InputError  # noqa: E402
from animamimic_addon.records import Mesh  # noqa: E402
from animamimic_addon.rig import RigConfig, make_rig  # noqa: E402
from animamimic_addon.rig.heuristic import heuristic_rig  # noqa: E402
from animamimic_addon.rig.quality import crosstalk, related_joints  # noqa: E402
from animamimic_addon.rig.voxels import voxelize  # noqa: E402


def _mesh(tm, name="m"):
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name=name)


def _part_of(P):
    d = np.stack([creature._seg_dist(P, a, b) / r for a, b, r in creature.PARTS], 1)
    return np.argmin(d, 1)


def _part_crosstalk(rig, V):
    """Share of vertices with > 5 % weight on joints of a non-adjacent capsule (legs vs legs, tail...)."""
    vp, jp = _part_of(V), _part_of(rig.heads.astype(np.float64))
    adj = np.eye(8, dtype=bool)
    adj[0, :] = adj[:, 0] = True
    adj[5, 6] = adj[6, 5] = True
    W = rig.dense_weights(len(V))
    return float(((W * ~adj[vp][:, jp]).sum(1) > 0.05).mean())


def _leaves(rig):
    nc = np.bincount(rig.parents[rig.parents >= 0], minlength=rig.n_joints)
    return int((nc == 0).sum())


@pytest.fixture(scope="module")
def plated_rig():
    tm = creature.plated(300)
    m = _mesh(tm, "plated")
    return tm, m, heuristic_rig(m)


@pytest.mark.parametrize("kind", ["union", "soup"])
def test_creature_tree(kind):
    tm = getattr(creature, kind)()
    m = _mesh(tm, kind)
    rig = heuristic_rig(m)
    rig.validate(m.n_vertices)
    assert (rig.parents == -1).sum() == 1  # a single tree
    assert _leaves(rig) == creature.N_ENDS  # 4 feet, head, tail
    assert 12 <= rig.n_joints <= 60
    # every joint inside the volume (winding number of the input)
    import igl

    w = igl.fast_winding_number(np.asarray(tm.vertices, float), np.asarray(tm.faces), rig.heads.astype(float))
    assert (np.abs(w) > 0.5).all()
    assert _part_crosstalk(rig, np.asarray(tm.vertices)) < 0.03
    assert crosstalk(rig) < 0.08
    # each leg has its own socket: leg joints do not share a parent with the other legs' joints
    legs = [j for j, n in enumerate(rig.names) if n.startswith("leg")]
    assert len(legs) >= 8
    assert len({rig.names[j].split("_0")[0] for j in legs}) == 4  # four distinct leg chains


def test_plated_pieces_rigid(plated_rig):
    tm, m, rig = plated_rig
    rig.validate(m.n_vertices)
    assert _leaves(rig) == creature.N_ENDS
    assert rig.meta["rigid_pieces"] >= 300
    body = len(creature.soup().vertices)
    W = rig.dense_weights(m.n_vertices)
    plates = W[body:].reshape(-1, 8, rig.n_joints)  # each box keeps its own 8 vertices
    spread = np.abs(plates - plates[:, :1]).sum(-1).max()
    assert spread < 1e-5, spread
    assert _part_crosstalk(rig, np.asarray(tm.vertices)) < 0.03


def test_names_and_tails(plated_rig):
    _, m, rig = plated_rig
    assert len(set(rig.names)) == rig.n_joints
    assert rig.names[0] in ("hips", "root")
    assert any(n.endswith(("_L_00", "_L_01")) for n in rig.names) and any("_R_" in n for n in rig.names)
    assert any(n.startswith("tail") for n in rig.names) and any(n.startswith("neck") for n in rig.names)
    # tails: never at the head; rest frames are identity rotations
    assert (np.linalg.norm(rig.tails - rig.heads, axis=1) > 1e-4 * m.diagonal()).all()
    assert np.allclose(rig.rest[:, :3, :3], np.eye(3))


def test_related_joints_definition():
    par = np.array([-1, 0, 1, 2, 0, 4, 5])  # root with two limbs: socket 1 -> 2 -> 3, socket 4 -> 5 -> 6
    R = related_joints(par)
    assert R[1, 4] and R[2, 4] and R[4, 2]  # sockets blend across the junction
    assert not R[2, 5] and not R[3, 6] and not R[3, 5]  # the limbs proper do not
    assert R[0, 6] and R[3, 0] and R[1, 3]  # one root path


@pytest.mark.parametrize("scale", [1e-4, 1e4])
def test_scale_invariant_topology(scale):
    tm = creature.soup()
    base = heuristic_rig(_mesh(tm))
    s = tm.copy()
    s.apply_scale(scale)
    r = heuristic_rig(_mesh(s))
    assert r.n_joints == base.n_joints
    assert np.array_equal(r.parents, base.parents)
    assert np.allclose(r.heads / scale, base.heads, atol=1e-3 * tm.scale)


def test_open_sheet_gets_a_rig():
    sheet = trimesh.creation.box([1.0, 0.4, 0.001])  # closed box, but 1 mm thick: below the pitch
    grid = trimesh.Trimesh(*trimesh.remesh.subdivide_to_size(
        np.array([[0, 0, 0], [1, 0, 0], [1, 0.4, 0], [0, 0.4, 0]], float), np.array([[0, 1, 2], [0, 2, 3]]), 0.05))
    for tm in (grid, sheet):
        m = _mesh(tm, "sheet")
        rig = heuristic_rig(m)
        rig.validate(m.n_vertices)
        assert rig.n_joints >= 1
        g = voxelize(np.asarray(tm.vertices), np.asarray(tm.faces))
        assert g.inside.any()


def test_single_triangle():
    m = Mesh(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], float), np.array([[0, 1, 2]]), name="tri")
    rig = heuristic_rig(m)
    rig.validate(3)
    assert np.all(np.isfinite(rig.rest))


@pytest.mark.parametrize("bad,msg", [
    (Mesh(np.zeros((0, 3)), np.zeros((0, 3), int), name="empty"), "no faces"),
    (Mesh(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]), name="nan"), "NaN"),
    (Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), name="point"), "zero size"),
    (Mesh(np.eye(3), np.array([[0, 1, 5]]), name="idx"), "outside"),
])
def test_bad_input_messages(bad, msg):
    with pytest.raises(InputError, match=msg) as e:
        heuristic_rig(bad)
    assert "\n" not in str(e.value)


def test_time_budget_message():
    m = _mesh(creature.soup())
    with pytest.raises(InputError, match="time budget"):
        heuristic_rig(m, RigConfig(time_budget_s=0.0))


def test_make_rig_dispatch():
    m = _mesh(creature.soup())
    with pytest.raises(InputError, match="Blender bridge"):
        make_rig(m, RigConfig(source="armature"))
    with pytest.raises(InputError, match="unknown"):
        make_rig(m, RigConfig(source="magic"))
    with pytest.raises(InputError, match="needs a file"):
        make_rig(m, RigConfig(source="rignet"))


def test_progress_and_cancel():
    from animamimic_addon.errors import Cancelled
    from animamimic_addon.job import Job

    m = _mesh(creature.soup())
    seen = []
    job = Job(lambda ctx: heuristic_rig(m, RigConfig(), ctx))
    job.on_progress = lambda p: seen.append(p.message)
    rig = job.run()
    assert seen[-1] == "done" and "skin weights" in seen
    rig.validate(m.n_vertices)
    job = Job(lambda ctx: heuristic_rig(m, RigConfig(), ctx))
    job.cancel()
    with pytest.raises(Cancelled):
        job.run()


def _big_mesh(n_faces=200_000):
    tm = creature.union(pitch=0.02, smooth=2)
    while len(tm.faces) < n_faces:
        tm = tm.subdivide()
    return tm


def test_large_mesh_proxy_quick():
    """~57k faces: solved on the 30k-face proxy and transferred; small enough for the default run."""
    tm = creature.union(pitch=0.02, smooth=2).subdivide()
    m = _mesh(tm, "big")
    t = time.time()
    rig = heuristic_rig(m)
    rig.validate(m.n_vertices)
    assert rig.meta["proxy_vertices"] < m.n_vertices
    assert _leaves(rig) == creature.N_ENDS
    assert _part_crosstalk(rig, np.asarray(tm.vertices)) < 0.03
    assert time.time() - t < 60


@pytest.mark.slow
def test_200k_faces_within_budget():
    tm = _big_mesh()
    m = _mesh(tm, "huge")
    assert m.n_faces >= 200_000
    t = time.time()
    rig = heuristic_rig(m, RigConfig(time_budget_s=120))
    rig.validate(m.n_vertices)
    assert time.time() - t < 120
    assert _leaves(rig) == creature.N_ENDS
