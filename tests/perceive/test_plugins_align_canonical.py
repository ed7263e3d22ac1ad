"""Learned plug-ins' missing-weights path, alignment/aspect helpers, depth normalisation, canonical view."""
import json
import os

import numpy as np
import pytest
import torch

from animamimic_addon import plugins
from animamimic_addon.errors import InputError, MissingWeights
from animamimic_addon.perceive import align, canonical
from animamimic_addon.perceive.config import PerceiveConfig
from animamimic_addon.perceive.depth import DepthAnythingV2, VGGTDepth, normalise_depth
from animamimic_addon.perceive.masks import KeyMasker, Sam2Masker, suggest_background
from animamimic_addon.perceive.tracks import AllTrackerTracker, CoTracker3Tracker, LKTracker
from animamimic_addon.records import Camera

from .synth import textured_disc


@pytest.mark.parametrize("plug, fname", [
    (lambda d: Sam2Masker(weights_dir=d), "sam2.1_hiera_tiny.pt"),
    (lambda d: CoTracker3Tracker(weights_dir=d), "scaled_offline.pth"),
    (lambda d: AllTrackerTracker(weights_dir=d), "alltracker.pth"),
    (lambda d: DepthAnythingV2(weights_dir=d), "depth_anything_v2_vits.pth"),
    (lambda d: VGGTDepth(checkpoint=os.path.join(d, "vggt_1b.pt")), "vggt_1b.pt"),
])
def test_missing_weights_are_named_and_never_downloaded(tmp_path, plug, fname):
    p = plug(str(tmp_path))
    ok, why = p.available()
    assert not ok and fname in why and str(tmp_path) in why
    with pytest.raises(MissingWeights) as e:
        p._load()
    assert fname in str(e.value) and "\n" not in str(e.value)
    assert list(tmp_path.iterdir()) == []  # nothing was fetched or written


def test_present_checkpoint_without_package_is_a_plain_input_error(tmp_path):
    ck = tmp_path / "sam2.1_hiera_tiny.pt"
    ck.write_bytes(b"not really a checkpoint")
    m = Sam2Masker(str(ck))
    ok, why = m.available()
    assert not ok and "sam2" in why and "pip install" in why
    with pytest.raises(InputError) as e:
        m._load()
    assert not isinstance(e.value, MissingWeights)


def test_factories_reject_unknown_names():
    for kind, key in [("mask", "perceive.mask"), ("tracks", "perceive.tracks"), ("depth", "perceive.depth")]:
        with pytest.raises(InputError, match=key):
            plugins.get(kind, "magic", PerceiveConfig())
    assert plugins.get("depth", PerceiveConfig().depth, PerceiveConfig()) is None  # off by default


def test_one_registry_for_every_plugin_kind(tmp_path):
    cfg = PerceiveConfig(weights_dir=str(tmp_path), sam2_checkpoint="sam.pt")
    assert isinstance(plugins.get("mask", "key", cfg), KeyMasker)
    assert isinstance(plugins.get("tracks", "lk", cfg), LKTracker) and plugins.get("tracks", "lk", cfg).name == "lk"
    sam = plugins.get("mask", "sam2", cfg, "cpu")
    assert isinstance(sam, Sam2Masker) and sam.checkpoint == tmp_path / "sam.pt"  # settings from the config
    ok, why = plugins.available("mask", "sam2", cfg)
    assert not ok and "sam.pt" in why  # a plain missing-weights message
    assert plugins.available("tracks", "flow") == (True, "built in (OpenCV)")
    assert plugins.available("depth", "none") == (True, "off")
    assert not plugins.available("depth", "magic")[0]
    for kind in plugins.KINDS:  # every built-in has a panel entry, and listing them imports nothing new
        items = plugins.enum_items(kind)
        assert [i[0] for i in items] == plugins.names(kind) and all(len(i) == 3 and i[2] for i in items)

    class Echo:
        """Echo masker (test)."""

        name = "echo"

        @classmethod
        def from_config(cls, cfg, device="cpu"):
            return cls()

        def available(self):
            return True, "ready"

    plugins.register("mask", "echo", Echo)
    try:
        assert isinstance(plugins.get("mask", "echo", cfg), plugins.Plugin)
        assert ("echo", "Echo", "Echo masker (test).") in plugins.enum_items("mask")
    finally:
        del plugins._REGISTRY["mask"]["echo"]


def test_depth_normalisation_is_shift_scale_invariant_and_masked():
    g = torch.Generator().manual_seed(0)
    d = torch.rand(3, 20, 24, generator=g) + 1.0
    m = torch.zeros(3, 20, 24)
    m[:2, 5:15, 4:20] = 1  # frame 2 has an empty mask
    n = normalise_depth(d, m)
    assert torch.isfinite(n).all() and n[2].abs().max() == 0 and n[0][m[0] == 0].abs().max() == 0
    inside = n[0][m[0] > 0]
    assert abs(float(inside.median())) < 0.1 and abs(float(inside.abs().mean()) - 1) < 1e-3
    assert torch.allclose(normalise_depth(3.0 * d + 7.0, m), n, atol=1e-4)
    d.requires_grad_(True)
    normalise_depth(d, m).square().sum().backward()
    assert torch.isfinite(d.grad).all()


def test_misalignment_is_measured_in_pixels():
    ims, gt, _, _ = textured_disc(T=1, size=96, radius=20)
    shifted = np.roll(gt[0], (3, -5), axis=(0, 1))
    r = align.compare_to_canonical(ims[0], shifted.astype(np.float32), frame0_mask=gt[0].astype(np.float32),
                                   warn_px=4.0)
    assert abs(r["shift_px"][0] - 5) < 0.2 and abs(r["shift_px"][1] + 3) < 0.2
    assert abs(r["misalign_px"] - np.hypot(3, 5)) < 0.5 and "misaligned" in r["message"]
    ok = align.compare_to_canonical(ims[0], gt[0].astype(np.float32), canonical_image=ims[0], warn_px=4.0)
    assert ok["message"] is None and ok["misalign_px"] < 0.5 and max(map(abs, ok["phase_px"])) < 0.5


@pytest.mark.parametrize("made_by, policy", [("pad", "crop"), ("crop", "letterbox"), ("stretch", "stretch")])
def test_auto_aspect_policy_undoes_how_frames_were_made(made_by, policy):
    ims, gt, _, _ = textured_disc(T=2, size=96, radius=20)
    cam = Camera(np.array([[80.0, 0, 48], [0, 80.0, 48], [0, 0, 1]]), np.eye(4), 96, 96)
    if made_by == "pad":
        pad = np.ones((2, 96, 24, 3), np.float32)
        made = np.concatenate([pad, ims, pad], 2)
    elif made_by == "crop":
        made = ims[:, 18:78]
    else:
        import cv2

        made = np.stack([cv2.resize(im, (144, 96)) for im in ims])
    assert align.aspect_message(made.shape[1], made.shape[2], cam) is not None
    out, used, msg = align.conform_frames(made, cam, "auto", gt[0].astype(np.float32), (1, 1, 1))
    assert used == policy and out.shape == (2, 96, 96, 3) and policy in msg
    if made_by != "crop":
        assert align.iou(align.silhouette(out[0], (1, 1, 1)), gt[0]) > 0.95


def test_canonical_view_save_and_prompt(assets_dir, tmp_path):
    from animamimic_addon.io import gltf

    mesh = gltf.load_asset(str(assets_dir / "khronos_RiggedSimple.glb")).mesh
    img, cam = canonical.canonical_view(mesh, res=96)
    assert img.shape == (96, 96, 3) and cam.width == cam.height == 96
    assert np.allclose(img[0, 0], 1.0) and (np.abs(img - 1).sum(-1) > 0.1).mean() > 0.02  # object on white
    img2, cam2 = canonical.canonical_view(mesh, cam=cam, background=(0.1, 0.6, 0.25))
    assert cam2 is cam and np.allclose(img2[0, 0], (0.1, 0.6, 0.25), atol=1e-5)
    img3, _ = canonical.canonical_view(mesh, cam=cam, background="auto")
    name, colour = suggest_background(img, (np.abs(img - 1).sum(-1) > 0.05).astype(np.float32))
    assert np.allclose(img3[0, 0], colour, atol=1e-5)
    assert name in canonical.motion_prompt("x", background=img3[0, 0])
    prompt = canonical.motion_prompt("Rigged_Simple_mesh.001", action="bends from side to side", background=colour)
    assert "rigged simple" in prompt and "bends from side to side" in prompt and name in prompt
    paths = canonical.save_canonical(tmp_path / "canon", img, cam, prompt)
    assert sorted(os.listdir(tmp_path / "canon")) == ["camera.json", "canonical.png", "prompt.txt"]
    assert Camera.from_dict(json.loads(open(paths["camera"]).read())).to_dict() == cam.to_dict()
    back, cam_b, prompt_b = canonical.load_canonical(tmp_path / "canon")
    assert np.abs(back - img).max() <= 1 / 255 + 1e-6 and prompt_b == prompt and cam_b.to_dict() == cam.to_dict()
    with pytest.raises(InputError):
        canonical.save_canonical(tmp_path / "bad", img[:50], cam, prompt)
    with pytest.raises(InputError):
        canonical.motion_prompt("x", template="A {nmae}")
    with pytest.raises(InputError):
        canonical.load_canonical(tmp_path / "nothing")
