import numpy as np
import torch
import warp as wp

from animamimic_addon.physics import fem
from animamimic_addon.physics import tets as tetmod


def _elements(seed=0, n=3):
    v, t = tetmod.box_tets((n, 1, 1), (0, 0, 0), (0.3, 0.1, 0.1))
    el = fem.Elements(v, t, 0.4)
    rng = np.random.default_rng(seed)
    x = torch.tensor(v + 0.02 * rng.standard_normal(v.shape))
    E = torch.tensor(rng.uniform(1e4, 5e4, len(t)))
    return v, t, el, x, E


def _total(el, x, E):
    e, g, _ = el.evaluate(x, E)
    return float(e.sum()), el.scatter_grad(g).clone()


def test_rest_and_rigid_motion_have_zero_energy_and_force():
    v, t, el, _, E = _elements()
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    for x in (torch.tensor(v), torch.tensor(v @ R.T + 0.3)):
        e, g = _total(el, x, E)
        assert abs(e) < 1e-12 and g.abs().max() < 1e-9


def test_gradient_matches_finite_differences():
    v, t, el, x, E = _elements(1)
    _, g = _total(el, x, E)
    eps = 1e-6
    for i, k in [(0, 0), (3, 1), (7, 2), (10, 0)]:
        xp, xm = x.clone(), x.clone()
        xp[i, k] += eps
        xm[i, k] -= eps
        fd = (_total(el, xp, E)[0] - _total(el, xm, E)[0]) / (2 * eps)
        assert abs(fd - g[i, k].item()) < 1e-6 * max(1.0, g.abs().max().item())


def test_exact_hessian_matches_finite_differences_and_projection_is_psd():
    v, t = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1.0]]), np.array([[0, 1, 2, 3]])
    el = fem.Elements(v, t, 0.45)
    E = torch.tensor([1e3])
    rng = np.random.default_rng(2)
    for trial in range(4):
        x = torch.tensor(v + 0.3 * rng.standard_normal((4, 3)))
        H = el.evaluate(x, E, fem.HESS_EXACT)[2][0].clone().reshape(4, 4, 3, 3).permute(0, 2, 1, 3).reshape(12, 12)
        Hfd = torch.zeros(12, 12, dtype=torch.float64)
        for c in range(12):
            xp, xm = x.clone(), x.clone()
            xp.view(-1)[c] += 1e-6
            xm.view(-1)[c] -= 1e-6
            gp = el.evaluate(xp, E)[1].clone().reshape(-1)
            gm = el.evaluate(xm, E)[1].clone().reshape(-1)
            Hfd[:, c] = (gp - gm) / 2e-6
        assert (H - Hfd).abs().max() < 1e-5 * H.abs().max()
        assert torch.allclose(H, H.T)
        Hp = el.evaluate(x, E, fem.HESS_PROJECTED)[2][0].reshape(4, 4, 3, 3).permute(0, 2, 1, 3).reshape(12, 12)
        assert torch.linalg.eigvalsh(Hp).min() > -1e-9 * H.abs().max()


def test_hand_written_gradient_matches_warp_tape_and_energy_is_linear_in_E():
    v, t, el, x, E = _elements(3)
    _, g = _total(el, x, E)
    dev = "cpu"
    wx = wp.array(x.numpy(), dtype=wp.vec3d, device=dev, requires_grad=True)
    energy = wp.zeros(len(t), dtype=wp.float64, device=dev, requires_grad=True)
    grad = wp.zeros((len(t), 4), dtype=wp.vec3d, device=dev)
    hess = wp.zeros((len(t), 16), dtype=wp.mat33d, device=dev)
    wE = wp.array(E.numpy(), dtype=wp.float64, device=dev, requires_grad=True)
    tape = wp.Tape()
    with tape:
        wp.launch(fem.element_kernel, dim=len(t), device=dev,
                  inputs=[wx, el._w_tets, el._w_dm, el._w_vol, wE, wp.float64(0.4), 0],
                  outputs=[energy, grad, hess])
    tape.backward(grads={energy: wp.ones(len(t), dtype=wp.float64, device=dev)})
    assert np.abs(wx.grad.numpy() - g.numpy()).max() < 1e-9 * np.abs(g.numpy()).max()
    # dPsi/dE_e = Psi_e / E_e (energy linear in E)
    assert np.allclose(wE.grad.numpy() * E.numpy(), energy.numpy(), rtol=1e-9, atol=1e-15)


def test_lumped_mass_sums_to_total_mass():
    v, t, el, _, _ = _elements()
    m = el.lumped_mass(1000.0)
    assert abs(float(m.sum()) - 1000.0 * 0.3 * 0.1 * 0.1) < 1e-9
