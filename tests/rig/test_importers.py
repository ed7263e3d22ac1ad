"""Rig importers (UniRig npz, RigNet txt, glTF) and rigger plug-ins."""
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).parent))
import creature  # noqa: E402

from animamimic_addon import plugins  # noqa: E402
from animamimic_addon.errors import InputError, MissingWeights  # noqa: E402
from animamimic_addon.records import Mesh  # noqa: E402
from animamimic_addon.rig import RigConfig, make_rig  # noqa: E402
from animamimic_addon.rig.importers import rig_from_gltf, rig_from_rignet, rig_from_unirig  # noqa: E402
from animamimic_addon.rig.plugins import HeuristicRigger, Rigger, UniRigRigger  # noqa: E402

# a hand-made skeleton for the procedural creature (Z up): hips, spine, head, tail, 4 legs
JOINTS = {
    "hips": ((0.0, 0.0, 0.6), None), "chest": ((0.3, 0.0, 0.6), "hips"), "head": ((0.65, 0.0, 0.9), "chest"),
    "tail": ((-0.45, 0.0, 0.62), "hips"),
    "fl": ((0.3, 0.12, 0.5), "chest"), "fr": ((0.3, -0.12, 0.5), "chest"),
    "hl": ((-0.3, 0.12, 0.5), "hips"), "hr": ((-0.3, -0.12, 0.5), "hips"),
}


@pytest.fixture(scope="module")
def mesh():
    tm = creature.soup()
    return Mesh(np.asarray(tm.vertices), np.asarray(tm.faces), name="creature")


def _nearest_joint_weights(V, heads):
    d = np.linalg.norm(V[:, None] - heads[None], axis=2)
    W = np.exp(-(d / 0.05) ** 2)
    W[W < 1e-3] = 0
    W[np.arange(len(V)), d.argmin(1)] += 1e-3
    return W / W.sum(1, keepdims=True)


def _unsorted():
    """Joint lists in an order where some children come before their parents."""
    names = ["fl", "head", "chest", "hips", "tail", "fr", "hl", "hr"]
    heads = np.array([JOINTS[n][0] for n in names])
    parents = [None if JOINTS[n][1] is None else names.index(JOINTS[n][1]) for n in names]
    return names, heads, parents


def test_unirig_npz_normalised_yup(tmp_path, mesh):
    names, heads, parents = _unsorted()
    V = mesh.vertices.astype(np.float64)
    W = _nearest_joint_weights(V, heads)
    # UniRig frame: Y up, normalised into [-1, 1]; vertices shuffled (a different vertex order)
    to_y = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], float)
    c = 0.5 * (V.min(0) + V.max(0)) @ to_y.T
    s = np.ptp(V, 0).max() / 2
    perm = np.random.default_rng(0).permutation(len(V))
    norm = lambda P: (P @ to_y.T - c) / s  # noqa: E731
    np.savez(tmp_path / "predict_skin.npz", joints=norm(heads), tails=norm(heads + [0, 0, 0.05]),
             parents=np.array(parents, dtype=object), names=np.array(names), skin=W[perm], vertices=norm(V[perm]),
             faces=np.argsort(perm)[mesh.faces])
    rig = rig_from_unirig(tmp_path / "predict_skin.npz", mesh)
    rig.validate(mesh.n_vertices)
    assert rig.meta["frame"] == "y-up+bbox"
    assert rig.names[0] == "hips" and rig.parents[0] == -1
    for j, n in enumerate(rig.names):
        assert np.allclose(rig.heads[j], JOINTS[n][0], atol=1e-4)
        p = JOINTS[n][1]
        assert (rig.parents[j] == -1) if p is None else rig.names[rig.parents[j]] == p
    Wr = rig.dense_weights(mesh.n_vertices)
    order = [names.index(n) for n in rig.names]
    top = np.argmax(W[:, order], 1)
    assert (np.argmax(Wr, 1) == top).mean() > 0.99
    # skeleton-only npz: weights come from bone heat
    np.savez(tmp_path / "predict_skeleton.npz", joints=heads, parents=np.array(parents, dtype=object),
             names=np.array(names))
    rig2 = make_rig(mesh, RigConfig(source="unirig", path=str(tmp_path / "predict_skeleton.npz")))
    rig2.validate(mesh.n_vertices)
    assert rig2.meta["frame"] == "as-is" and "bone heat" in rig2.meta["weights"]


def test_unirig_npz_bad(tmp_path, mesh):
    np.savez(tmp_path / "x.npz", joints=np.zeros((2, 3)))
    with pytest.raises(InputError, match="parents"):
        rig_from_unirig(tmp_path / "x.npz", mesh)
    np.savez(tmp_path / "y.npz", joints=np.zeros((2, 3)), parents=np.array([None, 5], dtype=object))
    with pytest.raises(InputError, match="parents"):
        rig_from_unirig(tmp_path / "y.npz", mesh)


def test_rignet_txt(tmp_path, mesh):
    names, heads, parents = _unsorted()
    W = _nearest_joint_weights(mesh.vertices.astype(np.float64), heads)
    lines = [f"joints {n} {x:.6f} {y:.6f} {z:.6f}" for n, (x, y, z) in zip(names, heads)]
    lines.append("root hips")
    lines += [f"hier {names[p]} {names[j]}" for j, p in enumerate(parents) if p is not None]
    for i, row in enumerate(W):
        nz = np.nonzero(row)[0]
        lines.append(f"skin {i} " + " ".join(f"{names[j]} {row[j]:.6f}" for j in nz))
    p = tmp_path / "creature_rig.txt"
    p.write_text("\n".join(lines) + "\n")
    rig = make_rig(mesh, RigConfig(source="rignet", path=str(p)))
    rig.validate(mesh.n_vertices)
    assert rig.meta["source"] == "rignet" and rig.meta["frame"] == "as-is"
    assert rig.names[0] == "hips" and sorted(rig.names) == sorted(names)
    assert np.allclose(rig.heads[rig.names.index("head")], JOINTS["head"][0], atol=1e-5)
    order = [names.index(n) for n in rig.names]
    assert (np.argmax(rig.dense_weights(mesh.n_vertices), 1) == np.argmax(W[:, order], 1)).mean() > 0.99
    assert rig.tails is not None and rig.tails.shape == (len(names), 3)
    # errors name the problem
    bad = tmp_path / "bad_rig.txt"
    bad.write_text("joints a 0 0 0\nhier a b\n")
    with pytest.raises(InputError, match="unknown joint"):
        rig_from_rignet(bad, mesh)
    bad.write_text(f"joints a 0 0 0.6\nroot a\nskin {mesh.n_vertices + 3} a 1.0\n")
    with pytest.raises(InputError, match="vertices"):
        rig_from_rignet(bad, mesh)
    bad.write_text("joints a 0 zero 0\n")
    with pytest.raises(InputError, match="line 1"):
        rig_from_rignet(bad, mesh)


def test_gltf_rig_same_and_transferred(assets_dir):
    from animamimic_addon.io import gltf

    path = assets_dir / "khronos_CesiumMan.glb"
    asset = gltf.load_asset(path)
    rig = rig_from_gltf(path, asset.mesh)
    rig.validate(asset.mesh.n_vertices)
    assert rig.names == asset.rig.names
    assert np.allclose(rig.rest, asset.rig.rest, atol=1e-5)
    assert np.abs(rig.dense_weights() - asset.rig.dense_weights(asset.mesh.n_vertices)).max() < 1e-5
    # a mesh with another vertex order: weights follow the geometry
    perm = np.random.default_rng(1).permutation(asset.mesh.n_vertices)
    inv = np.argsort(perm)
    m2 = Mesh(asset.mesh.vertices[perm], inv[asset.mesh.faces], name="shuffled")
    r2 = make_rig(m2, RigConfig(source="file", path=str(path)))
    W0 = asset.rig.dense_weights(asset.mesh.n_vertices)[perm]
    assert np.abs(r2.dense_weights() - W0).sum(1).mean() < 0.05


def test_file_source_errors(tmp_path, mesh):
    with pytest.raises(InputError, match="does not exist"):
        make_rig(mesh, RigConfig(source="file", path=str(tmp_path / "none.glb")))
    (tmp_path / "a.fbx").write_bytes(b"x")
    with pytest.raises(InputError, match="FBX"):
        make_rig(mesh, RigConfig(source="file", path=str(tmp_path / "a.fbx")))


def test_unirig_missing_weights(tmp_path, mesh):
    r = UniRigRigger(RigConfig(source="unirig", path=str(tmp_path)))
    ok, why = r.available()
    assert not ok and "model.ckpt" in why and "generate_skeleton.sh" in why
    with pytest.raises(MissingWeights, match="checkpoint"):
        r.skeleton(mesh)
    with pytest.raises(MissingWeights):
        make_rig(mesh, RigConfig(source="unirig", path=str(tmp_path)))
    # a checkout with scripts and checkpoints still reports packages / CUDA it lacks
    for f in ("launch/inference/generate_skeleton.sh", "launch/inference/generate_skin.sh", "run.py",
              "experiments/skeleton/articulation-xl_quantization_256/model.ckpt",
              "experiments/skin/articulation-xl/model.ckpt"):
        (tmp_path / f).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / f).write_text("")
    ok, why = r.available()
    assert not ok and "flash_attn" in why and "model.ckpt" not in why
    ok, why = UniRigRigger(RigConfig(source="unirig")).available()
    assert not ok and "rig.path" in why


def test_registry_and_two_step(mesh):
    assert {"heuristic", "unirig"} <= set(plugins.names("rigger"))
    h = plugins.get("rigger", "heuristic", RigConfig())
    assert isinstance(h, HeuristicRigger) and isinstance(h, Rigger) and h.available()[0]
    sk = h.skeleton(mesh)
    assert sk.meta["skinned"] is False and sk.skin_index.shape[0] == 0
    with pytest.raises(ValueError):
        sk.validate(mesh.n_vertices)  # a skeleton alone is not a finished rig
    rig = h.skin(mesh, sk)
    rig.validate(mesh.n_vertices)
    assert rig.names == sk.names
    with pytest.raises(InputError, match="unknown"):
        plugins.get("rigger", "nope", RigConfig())
