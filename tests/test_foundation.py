import numpy as np
import pytest
import torch

from animamimic_addon import config
from animamimic_addon import kinematics as kin
from animamimic_addon.errors import Cancelled, InputError
from animamimic_addon.job import Job
from animamimic_addon.records import Rig


def test_6d_roundtrip():
    R = kin.axis_angle_to_matrix(torch.randn(10, 3))
    assert torch.allclose(kin.rotation_6d_to_matrix(kin.matrix_to_rotation_6d(R)), R, atol=1e-5)
    assert torch.allclose(R @ R.transpose(-1, -2), torch.eye(3).expand(10, 3, 3), atol=1e-5)


def _chain_rig():
    rest = np.tile(np.eye(4, dtype=np.float32), (2, 1, 1))
    rest[1, :3, 3] = [0, 0, 1]
    verts = np.array([[0, 0, 0.5], [0, 0, 1.5]], np.float32)
    rig = Rig(["a", "b"], [-1, 0], rest, np.array([[0, 1], [1, 0]]), np.array([[1, 0], [1, 0]], np.float32))
    return rig, verts


def test_fk_lbs_rotates_child_about_its_joint():
    rig, verts = _chain_rig()
    rig.validate(2)
    R = torch.eye(3).repeat(1, 2, 1, 1)
    R[0, 1] = kin.axis_angle_to_matrix(torch.tensor([np.pi / 2, 0, 0]))
    out = kin.pose_vertices(rig, R, torch.zeros(1, 2, 3), torch.as_tensor(verts))[0]
    assert torch.allclose(out[0], torch.tensor([0, 0, 0.5]), atol=1e-6)
    assert torch.allclose(out[1], torch.tensor([0, -0.5, 1.0]), atol=1e-6)


def test_config_unknown_key_suggests():
    with pytest.raises(InputError, match="did you mean 'iterations'"):
        config.from_dict({"stage1": {"iteratons": 5}})
    cfg = config.from_dict({"stage1": {"iterations": 5, "weights": {"rgb": 0.5}}, "device": "cpu"})
    assert cfg.stage1.iterations == 5 and cfg.stage1.weights.rgb == 0.5
    with pytest.raises(InputError, match="expected an integer"):
        config.from_dict({"stage1": {"iterations": "many"}})



def test_config_settings_on_top_of_a_preset():
    cfg = config.with_settings(config.preset("quick"), ["stage2.levels=2", "stage2.crossing_guard=false",
                                                        "device=cpu", "stage1.weights.rgb = 0.25"])
    assert (cfg.stage2.levels, cfg.stage2.crossing_guard, cfg.device, cfg.stage1.weights.rgb) == (2, False, "cpu", 0.25)
    assert cfg.stage1.iterations == config.preset("quick").stage1.iterations  # the rest is the preset's
    for bad, msg in (("stage2.levelz=2", "did you mean 'levels'"), ("stage2.levels=true", "expected an integer"),
                     ("levels", "expected KEY=VALUE"), ("stage2.levels.x=1", "not a section")):
        with pytest.raises(InputError, match=msg):
            config.with_settings(config.Config(), [bad])

def test_job_cancel_and_result():
    def work(ctx, n):
        for i in range(n):
            ctx.progress("loop", i, n)
        return n

    assert Job(work, 3).run() == 3
    import threading

    gate = threading.Event()

    def slow(ctx):
        gate.wait(5)
        for i in range(1000000):
            ctx.progress("spin", i)

    j = Job(slow).start()
    j.cancel()
    gate.set()
    assert j.join(10) and j.cancelled
    with pytest.raises(Cancelled):
        j.result()


def test_checkpoint_roundtrip_and_keys(tmp_path):
    from animamimic_addon import checkpoint
    from animamimic_addon.records import Motion

    rig, _ = _chain_rig()
    checkpoint.save_rig(tmp_path / "r.npz", rig)
    back = checkpoint.load_rig(tmp_path / "r.npz")
    assert back.names == rig.names and np.array_equal(back.rest, rig.rest) and np.array_equal(back.parents, rig.parents)
    m = Motion.rest_pose(3, 2, 12.0, names=rig.names)
    m.translations[1, 1] = [0.1, 0.2, 0.3]
    checkpoint.save_motion(tmp_path / "m.npz", m, {"loss": [1.0, 0.5]})
    m2, rep = checkpoint.load_motion(tmp_path / "m.npz")
    assert np.array_equal(m2.translations, m.translations) and m2.fps == 12.0 and rep["loss"] == [1.0, 0.5]
    cfg = config.Config()
    k1 = checkpoint.content_key(rig.rest, cfg.stage1)
    cfg.stage1.iterations += 1
    assert checkpoint.content_key(rig.rest, cfg.stage1) != k1
    assert not list(tmp_path.glob(".*tmp"))
