"""A run killed inside stage 1 continues from the stage's last periodic checkpoint (parameters, Adam
moments, best-so-far, loss curve) and ends exactly where an uninterrupted run ends."""
from __future__ import annotations

import numpy as np
import pytest
from robustness_kit import tiny_config

from animamimic_addon import checkpoint
from animamimic_addon.errors import Cancelled
from animamimic_addon.fit import stage1


class KillAt:
    """A progress context that dies (like SIGKILL, nothing cleaned up) at a given stage-1 iteration."""

    def __init__(self, at):
        self.at, self.seen = at, []

    def progress(self, stage, iteration=0, total=0, **kw):
        self.seen.append(iteration)
        if stage == "stage1" and iteration >= self.at:
            raise Cancelled("killed")

    def check_cancel(self):
        pass


def test_killed_stage1_continues_from_its_checkpoint(demo, demo_rig, reference, tmp_path):
    mesh = demo[0]
    cfg = tiny_config(stage1__iterations=12, stage1__pre_iterations=3, stage1__track_occlusion_every=2,
                      stage1__checkpoint_every=4)
    ref_motion, ref_rep = stage1.fit_motion(mesh, demo_rig, reference, cfg)

    prog = checkpoint.Stage1Progress(tmp_path / "stage1.progress.npz", cfg.stage1.checkpoint_every)
    with pytest.raises(Cancelled):
        stage1.fit_motion(mesh, demo_rig, reference, cfg, ctx=KillAt(3 + 10), resume=prog)
    assert prog.path.is_file() and prog.load()["i"] == 8  # saved at main iterations 4 and 8

    ctx = KillAt(10 ** 9)
    motion, rep = stage1.fit_motion(mesh, demo_rig, reference, cfg, ctx=ctx, resume=prog)
    assert rep["resumed_from"] == 3 + 8 and min(ctx.seen) == 3 + 8 + 1  # no iteration before it ran again
    np.testing.assert_array_equal(motion.rotations, ref_motion.rotations)
    np.testing.assert_array_equal(motion.translations, ref_motion.translations)
    assert rep["loss"] == ref_rep["loss"] and rep["loss_curve"] == ref_rep["loss_curve"]


def test_unreadable_progress_file_starts_over(demo, demo_rig, reference, tmp_path):
    cfg = tiny_config(stage1__iterations=4, stage1__pre_iterations=0)
    prog = checkpoint.Stage1Progress(tmp_path / "p.npz", 2)
    prog.path.write_bytes(b"not an npz")
    motion, rep = stage1.fit_motion(demo[0], demo_rig, reference, cfg, resume=prog)
    assert "resumed_from" not in rep and rep["iterations"] == 4
