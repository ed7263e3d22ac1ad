import numpy as np
import torch

from animamimic_addon.physics import adjoint
from animamimic_addon.physics import solver as S
from animamimic_addon.physics import tets as tetmod


def _problem(adjoint_tol=1e-12):
    v, t = tetmod.box_tets((1, 1, 3), (0, 0, 0), (0.1, 0.1, 0.3))
    b = np.nonzero(v[:, 2] < 1e-9)[0]
    sysm = S.System(v, t, b, 1000.0, 0.4)
    cluster = torch.tensor((v[t].mean(1)[:, 2] > 0.15).astype(np.int64))
    B = []
    for a in np.linspace(0, 0.5, 4):
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        B.append(v[b] @ R.T + np.array([0.05 * a, 0, 0]))
    rng = np.random.default_rng(1)
    W = torch.tensor(rng.standard_normal((4, len(v), 3)))
    x0 = torch.tensor(v) + 0.01 * torch.tensor(rng.standard_normal(v.shape))
    x0[b] = torch.tensor(v[b])
    v0 = 0.1 * torch.tensor(rng.standard_normal(v.shape))
    opt = S.SolverOptions(newton_iters=30, newton_tol=1e-11, cg_tol=1e-12, cg_max_iter=2000,
                          adjoint_tol=adjoint_tol)  # 1e-12: exact gradients to compare with finite differences
    stats = {}

    def loss(logc, x0, v0):
        X = adjoint.rollout(sysm, logc[cluster], x0, v0, np.array(B), opt, 1 / 24, substeps=2, stats=stats)
        return (W * X).sum() + (X[-1] ** 2).sum()

    loss.stats = stats
    return sysm, loss, x0, v0


def test_adjoint_gradients_match_finite_differences():
    sysm, loss, x0, v0 = _problem()
    logc = torch.tensor([np.log(2e4), np.log(5e4)], requires_grad=True)
    x0r, v0r = x0.clone().requires_grad_(), v0.clone().requires_grad_()
    loss(logc, x0r, v0r).backward()
    with torch.no_grad():
        for k in range(2):
            d = torch.zeros(2, dtype=torch.float64)
            d[k] = 1e-5
            fd = (loss(logc + d, x0, v0) - loss(logc - d, x0, v0)) / 2e-5
            assert abs(fd - logc.grad[k]) < 1e-5 * abs(fd) + 1e-8, (k, fd, logc.grad[k])
        free = sysm.free_np
        for i, c in [(free[0], 0), (free[3], 2), (free[-1], 1)]:
            d = torch.zeros_like(x0)
            d[i, c] = 1e-6
            fdx = (loss(logc, x0 + d, v0) - loss(logc, x0 - d, v0)) / 2e-6
            fdv = (loss(logc, x0, v0 + d) - loss(logc, x0, v0 - d)) / 2e-6
            assert abs(fdx - x0r.grad[i, c]) < 1e-5 * abs(fdx) + 1e-7
            assert abs(fdv - v0r.grad[i, c]) < 1e-5 * abs(fdv) + 1e-7
        assert float(x0r.grad[sysm.boundary].abs().max()) == 0.0


def test_the_adjoint_tolerance_alone_sets_the_adjoint_solves_precision():
    """``adjoint_tol`` is the adjoint PCG's own tolerance (the forward solves stay at ``cg_tol``): the default 1e-3
    takes fewer iterations and keeps the gradient's direction (cosine > 0.999 with the exact one)."""
    grads, iters = [], []
    for tol in (1e-12, 1e-3):
        _, loss, x0, v0 = _problem(tol)
        logc = torch.tensor([np.log(2e4), np.log(5e4)], requires_grad=True)
        loss(logc, x0, v0).backward()
        grads.append(logc.grad.clone())
        iters.append(loss.stats["adjoint_cg_iters"])
    assert iters[1] < iters[0]
    assert float(torch.nn.functional.cosine_similarity(grads[0], grads[1], dim=0)) > 0.999
    assert S.SolverOptions().adjoint_tol == 1e-3
