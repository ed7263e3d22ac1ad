"""Ground plane and foot contact (fit/losses.py floor/stance terms, fit/stage1.py ground priors)."""
import math
import sys
from pathlib import Path

import numpy as np
import torch

from animamimic_addon.fit import stage1 as S
from animamimic_addon.fit.config import ArticulationConfig, GroundConfig
from animamimic_addon.fit.losses import floor_loss, ray_plane_points, stance_loss, stance_mask
from animamimic_addon.rig.articulation import classify

sys.path.insert(0, str(Path(__file__).parents[1] / "rig"))
from test_articulation import quadruped  # noqa: E402

EYE = torch.tensor([0.0, -4.0, 1.5])


def test_floor_only_below_the_plane():
    feet = torch.tensor([[[0.0, 0.0, 0.1], [0.0, 0.0, -0.2]]])
    assert abs(float(floor_loss(feet, 0.0, 2.0)) - 0.05) < 1e-7  # (0 + 0.2) / 2 feet / scale 2
    assert float(floor_loss(feet + torch.tensor([0, 0, 0.3]), 0.0, 1.0)) == 0.0


def test_stance_is_low_and_slow():
    rest = torch.zeros(2, 3)
    f = torch.tensor([[[0.0, 0, 0.0], [0.0, 0, 0.0]],
                      [[0.001, 0, 0.0], [0.3, 0, 0.0]],  # foot 1 moved fast
                      [[0.002, 0, 0.2], [0.3, 0, 0.0]]])  # foot 0 lifted
    m = stance_mask(f, rest, 0.0, 0.05, 0.05)
    assert m.tolist() == [[True, True], [True, False], [False, True]]


def test_a_foot_on_the_plane_gets_its_depth_from_its_pixel_ray():
    """A stance foot wrongly placed off the plane but on its pixel ray is moved along the ray onto the plane."""
    truth = torch.tensor([0.3, 0.5, 0.0])
    ray = truth - EYE
    start = EYE + 0.8 * ray  # same pixel, too near the camera (above the plane)
    foot = start.clone().requires_grad_(True)
    opt = torch.optim.SGD([foot], lr=0.002)  # plain gradient steps: the pull runs along the ray
    for _ in range(800):
        opt.zero_grad()
        f = foot[None, None]
        targets, ok = ray_plane_points(f, EYE, 0.0, math.sin(math.radians(3)))
        loss = stance_loss(f, torch.ones(1, 1, dtype=torch.bool), targets, ok, 1.0)
        loss.backward()
        opt.step()
    assert torch.allclose(foot.detach(), truth, atol=5e-3), foot
    d = (foot.detach() - EYE) / (foot.detach() - EYE).norm()
    assert float(d @ (ray / ray.norm())) > 1 - 1e-5  # still on the same pixel ray


def test_grazing_rays_and_sliding():
    f = torch.tensor([[[0.0, 10.0, 1.49]]])  # a ray almost parallel to the plane
    _, ok = ray_plane_points(f, EYE, 0.0, math.sin(math.radians(3)))
    assert not bool(ok.any())
    feet = torch.tensor([[[0.0, 0.0, 0.0]], [[0.1, 0.0, 0.0]]])  # a stance foot sliding 0.1
    st = torch.ones(2, 1, dtype=torch.bool)
    assert abs(float(stance_loss(feet, st, feet, torch.zeros_like(st), 1.0)) - 0.05) < 1e-6


def test_ground_priors_on_for_feet_off_without():
    mesh, rig = quadruped()
    lat = np.array([0.0, 1.0, 0.0])
    art = classify(rig, mesh.vertices, lat, ArticulationConfig())
    cam = type("Cam", (), {"world_to_cam": np.eye(4)})()
    assert S.ground_priors(art, cam, GroundConfig(), mesh.diagonal(), "cpu")[0] == []  # off by default
    on = GroundConfig(enabled=True)
    priors, note = S.ground_priors(art, cam, on, mesh.diagonal(), "cpu")
    assert [p.name for p in priors] == ["floor", "stance"] and "4 feet" in note
    assert S.ground_priors(art, cam, GroundConfig(enabled=False), 1.0, "cpu")[0] == []
    flying = mesh.vertices.copy()
    flying[flying[:, 0] < -0.5, 2] -= 0.8  # a tail hanging below the legs: no leg ends on the rest ground
    art2 = classify(rig, flying, lat, ArticulationConfig())
    assert S.ground_priors(art2, cam, on, 1.0, "cpu")[0] == []
    # the floor prior sees a foot pushed through the ground
    from animamimic_addon.fit.params import RigModel

    model = RigModel(rig, mesh.vertices)
    M = torch.eye(4).expand(2, rig.n_joints, 4, 4).clone()
    floor = priors[0]
    assert float(floor(model, None, M)) == 0.0
    M[1, :, 2, 3] = -0.1  # everything 0.1 down in frame 1
    assert float(floor(model, None, M)) > 0.0


def test_objective_lists_its_terms_and_priors():
    from animamimic_addon.config import Config

    s1 = Config().stage1
    loss_fn = type("L", (), {"use_track": True, "image_term_names": lambda self: ["mask", "rgb"]})()
    mesh, rig = quadruped()
    art = classify(rig, mesh.vertices, np.array([0.0, 1.0, 0.0]), ArticulationConfig())
    cam = type("Cam", (), {"world_to_cam": np.eye(4)})()
    ground, _ = S.ground_priors(art, cam, GroundConfig(enabled=True), 1.0, "cpu")
    terms = S.objective_terms(loss_fn, s1, [], ground, True)
    names = [n for n, _ in terms]
    assert names[:3] == ["track", "mask", "rgb"] and names[-3:] == ["floor", "stance", "articulation"]
    assert dict(terms)["floor"] == GroundConfig().floor
