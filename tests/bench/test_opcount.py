"""Host synchronisations and launches of a stage-1 iteration stay bounded (counted on the CPU)."""
import math

import torch

from animamimic_addon.bench.opcount import OpCounter
from animamimic_addon.config import Config
from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit import synthetic as syn
from animamimic_addon.fit.losses import VertexLoss
from animamimic_addon.fit.params import RigModel, init_params


def _iteration(n_frames=6, batch=3):
    mesh, rig, motion, verts, ref = syn.cylinder_scene(n_frames=n_frames, size=48, n_tracks=40)
    cfg = Config(device="cpu")
    cfg.render.resolution = 48
    cfg.stage1.batch_frames = batch
    loss = VertexLoss(mesh, ref, None, cfg, device="cpu")
    model = RigModel(rig, mesh.vertices, "cpu")
    params = init_params(n_frames, rig.n_joints, "cpu")
    batches = S.frame_batches(n_frames, batch)
    args = (model, params, loss, rig.parents, math.radians(90.0), 0.1, batches, n_frames, True)
    S.evaluate(*args)  # warm the per-mesh caches (weld, adjacency, index range)
    return args, len(batches)


def test_counter_sees_syncs_and_tolist():
    x = torch.arange(5.0)
    with OpCounter() as c:
        float(x.sum())
        (x > 2).nonzero()
        x[x > 1]
        x.tolist()
    assert c.syncs["_local_scalar_dense"] == 1 and c.syncs["nonzero"] == 1
    assert c.syncs["bool_index"] == 1 and c.syncs["tolist"] == 1


def test_stage1_iteration_syncs_only_in_the_renderer():
    args, n_batches = _iteration()
    with OpCounter() as c:
        S.evaluate(*args)
    outside = {k: v for k, v in c.sync_where.items() if "render/raster.py" not in k}
    # the loss terms of every batch come back in one read; per-term float() reads would be ~8 a batch
    assert sum(outside.values()) == 1 and all("tolist" in k for k in outside), outside
    # the renderer: at most 5 per render (sizes of the sparse pixel / edge lists), no scalar read per face check
    assert c.summary()["syncs"] - 1 <= 5 * n_batches, c.sync_where
    assert c.syncs["bool_index"] == 0


def test_forward_kinematics_launches_do_not_grow_with_joints_of_one_level():
    from animamimic_addon import kinematics as kin

    def ops(parents):
        J = len(parents)
        R = torch.eye(3).expand(2, J, 3, 3)
        with OpCounter(attribute=False) as c:
            kin.forward_kinematics(parents, torch.eye(4).expand(J, 4, 4), R, torch.zeros(2, J, 3))
        return c.summary()["ops"]

    star = lambda n: [-1] + [0] * (n - 1)  # noqa: E731 (one root, n - 1 children: two levels)
    assert ops(star(30)) == ops(star(4))
