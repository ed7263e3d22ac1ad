import numpy as np
import pytest
import torch

from animamimic_addon.physics import fem
from animamimic_addon.physics import solver as S
from animamimic_addon.physics import tets as tetmod


def _bar(shape=(2, 2, 6)):
    return tetmod.box_tets(shape, (0, 0, 0), (0.1, 0.1, 0.3))


def _system(v, t, boundary, youngs: float):
    """The System of the tets (density 1000, Poisson ratio 0.4) and a uniform float64 Young's modulus per tet."""
    return S.System(v, t, boundary, 1000.0, 0.4), torch.full((len(t),), youngs, dtype=torch.float64)


def test_static_equilibrium_at_rest_stays_at_rest():
    v, t = _bar()
    b = np.nonzero(v[:, 2] < 1e-9)[0]
    sysm, E = _system(v, t, b, 2e4)
    x0 = torch.tensor(v)
    res = S.simulate(sysm, (x0, torch.zeros_like(x0)), np.repeat(v[b][None], 6, 0), E, S.SolverOptions(), 1 / 24)
    assert (res.frames - x0).abs().max() < 1e-12
    assert res.stats["unconverged_steps"] == 0


def test_stretched_bar_relaxes_and_conserves_momentum_without_boundary():
    v, t = _bar()
    sysm, E = _system(v, t, np.zeros(0, np.int64), 2e4)
    x0 = torch.tensor(v * np.array([1.0, 1.0, 1.3]))
    v0 = torch.zeros_like(x0)
    v0[:, 0] = 0.2  # a uniform drift: momentum to conserve
    opt = S.SolverOptions(newton_iters=20, newton_tol=1e-9)
    res = S.simulate(sysm, (x0, v0), np.zeros((25, 0, 3)), E, opt, 1 / 24)
    X, m = res.frames, sysm.mass
    p0 = (m[:, None] * v0).sum(0)
    mom = torch.stack([(m[:, None] * (X[i + 1] - X[i])).sum(0) * 24 for i in range(len(X) - 1)])
    assert (mom - p0).abs().max() < 1e-9 * float(m.sum())
    length = X[:, :, 2].max(1).values - X[:, :, 2].min(1).values
    assert abs(float(length[0]) - 0.39) < 1e-12 and abs(float(length[-1]) - 0.3) < 0.01
    # backward Euler is dissipative: elastic energy at the end is far below the start
    e0 = float(sysm.el.evaluate(X[0], E)[0].sum())
    e1 = float(sysm.el.evaluate(X[-1], E)[0].sum())
    assert e1 < 0.05 * e0


def test_newton_converges_below_tolerance():
    v, t = _bar()
    b = np.nonzero(v[:, 2] < 1e-9)[0]
    sysm, E = _system(v, t, b, 1e4)
    x = torch.tensor(v)
    a = 0.4  # boundary jumps by a rotation: a large first step
    R = torch.tensor([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    opt = S.SolverOptions(newton_iters=30, newton_tol=1e-8)
    xn, info = S.newton_step(sysm, x, torch.zeros_like(x), x[b] @ R.T, E, 1 / 24, opt)
    assert info.converged and info.residual < 1e-8 and info.newton_iters >= 2
    xt = sysm.x_tilde(x, torch.zeros_like(x), 1 / 24, False)
    _, g, _, _ = sysm.potential(xn, xt, E, 1 / 24)
    f_ref = float(sysm.mass.mean()) * sysm.edge_length * 24 ** 2
    assert float(g[sysm.free].abs().max()) < 1e-8 * f_ref
    assert torch.allclose(xn[sysm.boundary], x[b] @ R.T)


def test_gravity_makes_a_cantilever_sag():
    v, t = tetmod.box_tets((6, 2, 2), (0, 0, 0), (0.3, 0.1, 0.1))
    b = np.nonzero(v[:, 0] < 1e-9)[0]
    sysm, E = _system(v, t, b, 5e4)
    x0 = torch.tensor(v)
    B = np.repeat(v[b][None], 8, 0)
    off = S.simulate(sysm, (x0, torch.zeros_like(x0)), B, E, S.SolverOptions(gravity=False), 1 / 24)
    on = S.simulate(sysm, (x0, torch.zeros_like(x0)), B, E, S.SolverOptions(gravity=True), 1 / 24)
    tip = v[:, 0] > 0.29
    assert (off.frames - x0).abs().max() < 1e-12
    assert float((on.frames[-1, tip, 2] - x0[tip, 2]).mean()) < -1e-3


def test_csr_matrix_matches_dense_assembly():
    v, t = _bar((1, 1, 2))
    b = np.array([0, 1])
    sysm, E = _system(v, t, b, 2e4)
    x = torch.tensor(v + 0.01 * np.random.default_rng(0).standard_normal(v.shape))
    He = sysm.el.evaluate(x, E, fem.HESS_EXACT)[2].clone()
    A, Dinv = sysm.matrix(He, 0.1)
    N = len(v)
    Hd = torch.zeros(3 * N, 3 * N, dtype=torch.float64)
    for e, tet in enumerate(t):
        for a in range(4):
            for c in range(4):
                Hd[3 * tet[a]:3 * tet[a] + 3, 3 * tet[c]:3 * tet[c] + 3] += He[e, 4 * a + c]
    Hd += torch.diag((sysm.mass / 0.01).repeat_interleave(3))
    f = torch.as_tensor(np.concatenate([3 * sysm.free_np[:, None] + k for k in range(3)], 1).reshape(-1))
    assert torch.allclose(A.dense(), Hd[f][:, f], atol=1e-9)
    rhs = torch.randn(sysm.n_free, 3, dtype=torch.float64)
    sol, it, rel, ok = S.pcg(A, Dinv, rhs, 1e-12, 500)
    assert ok and rel < 1e-12
    assert torch.allclose(A @ sol.reshape(-1), rhs.reshape(-1), atol=1e-9)



def test_graph_pcg_blocks_stop_where_the_host_checked_loop_stops():
    """GraphPCG (blocks of 16 iterations, replayed as CUDA graphs there, eager here) is pcg with deferred tests.

    Its matvec and preconditioner round differently from pcg's scipy ones, so late iterates differ
    by rounding; the stopping rules (tolerance, max_iter, negative curvature) must match.
    """
    v, t = tetmod.box_tets((4, 2, 2), (0, 0, 0), (0.4, 0.1, 0.1))
    sysm, E = _system(v, t, np.nonzero(v[:, 0] < 1e-9)[0], 2e4)
    x = torch.tensor(v + 0.01 * np.random.default_rng(1).standard_normal(v.shape))
    rhs = torch.randn(sysm.n_free, 3, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    b = rhs.reshape(-1)
    A, Dinv = sysm.matrix(sysm.el.evaluate(x, E, fem.HESS_PROJECTED)[2].clone(), 0.1)
    loop = S.GraphPCG(A.crow, A.col, A.n, "cpu")

    def residual(A_, sol):
        return float(torch.linalg.vector_norm(A_ @ sol - b) / torch.linalg.vector_norm(b))

    # max_iter inside the first block and across blocks: the same early iterates, count = max_iter
    for max_iter in (7, 16, 23):
        ref = S.pcg(A, Dinv, rhs, 1e-12, max_iter)
        got = loop.solve(A.vals, Dinv, b, 1e-12, max_iter)
        assert got[1] == ref[1] == max_iter and got[3]
        assert torch.allclose(got[0], ref[0].reshape(-1), rtol=1e-6, atol=1e-9 * float(ref[0].abs().max()))
    # to a tolerance: stops at the first iterate under it (its true residual), about when pcg does
    for A_, Dinv_ in (sysm.matrix(sysm.el.evaluate(x, E, fem.HESS_PROJECTED)[2].clone(), 0.1),
                      sysm.matrix(sysm.el.evaluate(x, 10 * E, fem.HESS_PROJECTED)[2].clone(), 0.1)):
        ref = S.pcg(A_, Dinv_, rhs, 1e-6, 500)
        got = loop.solve(A_.vals, Dinv_, b, 1e-6, 500)
        assert got[3] and got[2] <= 1e-6 and abs(residual(A_, got[0]) - got[2]) < 1e-9
        assert abs(got[1] - ref[1]) <= 2 and 16 < got[1] < 500
        at = loop.solve(A_.vals, Dinv_, b, 0.0, got[1])
        before = loop.solve(A_.vals, Dinv_, b, 0.0, got[1] - 1)
        assert at[2] == got[2] and torch.equal(at[0], got[0])  # the count names the iterate returned
        assert before[2] > 1e-6  # and the one before was not yet under the tolerance
    # an indefinite matrix (the exact Hessian of a crushed mesh, no mass): the same stop and iterate
    crushed = torch.tensor(v * np.array([1.0, 1.0, -0.3]) + 0.02 * np.random.default_rng(2).standard_normal(v.shape))
    A3, Dinv3 = sysm.matrix(sysm.el.evaluate(crushed, E, fem.HESS_EXACT)[2].clone(), 1e3)
    ref = S.pcg(A3, Dinv3, rhs, 1e-12, 500)
    got = loop.solve(A3.vals, Dinv3, b, 1e-12, 500)
    assert not ref[3] and not got[3] and got[1] == ref[1]
    assert torch.allclose(got[0], ref[0].reshape(-1), rtol=1e-6, atol=1e-9 * float(ref[0].abs().max()))
    # negative curvature at once (a negated matrix): the preconditioned residual, as pcg
    neg = S.CSR(A.crow, A.col, -A.vals, A.n)
    ref, got = S.pcg(neg, Dinv, rhs, 1e-8, 500), loop.solve(neg.vals, Dinv, b, 1e-8, 500)
    assert ref[1:] == got[1:] == (1, 1.0, False)
    assert torch.allclose(got[0], (Dinv @ rhs[..., None]).reshape(-1), rtol=1e-12, atol=0)
    assert loop.solve(A.vals, Dinv, torch.zeros_like(b), 1e-8, 500)[1:] == (0, 0.0, True)


def _bent_bar_clip(frames: int = 10):
    """(System at 2e4 Pa, boundary trajectory (T, Nb, 3), skinning-like guesses (T, N, 3)) of a bar whose top bends."""
    v, t = tetmod.box_tets((2, 2, 8), (0, 0, 0), (0.1, 0.1, 0.4))
    L = v[:, 2].max()
    bottom, top = np.nonzero(v[:, 2] < 1e-9)[0], np.nonzero(v[:, 2] > L - 1e-9)[0]
    sysm, E = _system(v, t, np.concatenate([bottom, top]), 2e4)
    B, G = [], []
    w = (v[:, 2] / L)[:, None]
    for f in range(frames):
        a = 0.6 * np.sin(np.pi * f / (frames - 1))
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        moved = (v - [0.05, 0.05, L]) @ R.T + [0.05, 0.05, L] + [0.03 * a, 0, 0]
        B.append(np.concatenate([v[bottom], moved[top]]))
        G.append((1 - w) * v + w * moved)
    return sysm, E, torch.tensor(v), np.array(B), np.array(G)


def test_inexact_newton_needs_far_fewer_pcg_iterations_for_the_same_trajectory():
    sysm, E, x0, B, G = _bent_bar_clip()
    runs = {}
    for forcing in (0.0, 0.1):
        opt = S.SolverOptions(cg_forcing=forcing)
        runs[forcing] = S.simulate(sysm, (x0, torch.zeros_like(x0)), B, E, opt, 1 / 24, guess_traj=G)
    exact, inexact = runs[0.0], runs[0.1]
    assert exact.stats["unconverged_steps"] == inexact.stats["unconverged_steps"] == 0
    assert inexact.stats["cg_iters"] < 0.6 * exact.stats["cg_iters"], (inexact.stats, exact.stats)
    assert inexact.stats["newton_iters"] <= 1.5 * exact.stats["newton_iters"]
    moved = float((exact.frames - x0).abs().max())
    assert float((inexact.frames - exact.frames).abs().max()) < 1e-3 * moved


def test_forcing_term_is_loose_far_from_the_solution_and_tight_near_it():
    opt = S.SolverOptions(cg_tol=1e-6, newton_tol=1e-4, cg_forcing=0.1)
    assert S.forcing_term(opt, 10.0, None, None) == 0.1  # first iteration
    assert S.forcing_term(opt, 1.0, 10.0, 0.1) == pytest.approx(0.009)  # 0.9 (1/10)^2
    assert S.forcing_term(opt, 1e-3, 1.0, 0.009) == pytest.approx(0.05)  # 0.5 newton_tol / r: no more is needed
    assert S.forcing_term(S.SolverOptions(cg_forcing=0.0, cg_tol=1e-6), 1.0, 10.0, 0.1) == 1e-6  # off: cg_tol


def test_warm_start_from_another_stiffness_saves_newton_iterations_for_the_same_trajectory():
    sysm, E, x0, B, G = _bent_bar_clip(16)
    opt = S.SolverOptions()
    state = (x0, torch.zeros_like(x0))
    first = S.simulate(sysm, state, B, E, opt, 1 / 24, guess_traj=G)
    cold = S.simulate(sysm, state, B, 1.5 * E, opt, 1 / 24, guess_traj=G)
    warm = S.simulate(sysm, state, B, 1.5 * E, opt, 1 / 24, guess_traj=G, warm_traj=first.frames)
    assert warm.stats["unconverged_steps"] == cold.stats["unconverged_steps"] == 0
    # 30 vs 43 here; about half on the demo horse (its skinned guess is further off)
    assert warm.stats["newton_iters"] < 0.85 * cold.stats["newton_iters"], (warm.stats, cold.stats)
    assert warm.stats["cg_iters"] < cold.stats["cg_iters"]
    moved = float((cold.frames - x0).abs().max())
    assert float((warm.frames - cold.frames).abs().max()) < 1e-3 * moved
