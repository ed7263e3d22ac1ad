"""Backward-Euler elastodynamics by Newton's method on the incremental potential.

One step from (x_n, v_n) with time step h solves

    x_{n+1} = argmin_x  Phi(x) = 1/(2 h^2) ||x - x_tilde||_M^2 + Psi(x),
    x_tilde = x_n + h v_n (+ h^2 g),       v_{n+1} = (x_{n+1} - x_n) / h,

over the free vertices, with the Dirichlet (boundary) vertices set to their prescribed
positions.  Newton tries the exact fixed-corotated Hessian (fem.py) first (quadratic
convergence while H = M/h^2 + d2Psi is SPD, the usual case near a solution); when PCG meets
negative curvature it switches to the per-element SPD projection (|eigenvalue| by default,
``projection='clamp'`` for max(eig, 0)) and retries the exact one once the residual has
dropped (``exact_retry``).  The linear solves are block-Jacobi PCG on a CSR matrix assembled
from zero-copy Warp buffers (scipy matvecs on CPU, torch sparse CSR on CUDA, where blocks of
PCG iterations replay as CUDA graphs, GraphPCG; warp.optim.linear.cg is avoided, it is ~30x
slow on CPU), each stopped at the Eisenstat-Walker forcing term (inexact Newton, ``cg_forcing``: loose far from
the solution, tight near it; about a quarter of the PCG iterations of solving every step to ``cg_tol``, for the
same converged states), and Armijo backtracking on Phi
globalises each step.  Initial guess: the lowest-Phi of x_tilde and the caller's guesses.  Convergence: the relative
residual
``||grad Phi||_inf / f_ref`` falls below ``newton_tol``, with ``f_ref = mean(m) L / h^2``
(the force that moves an average vertex by one mean edge length L in one step).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from . import fem

GRAVITY = (0.0, 0.0, -9.81)  # world Z up


@dataclass
class SolverOptions:
    newton_iters: int = 10
    newton_tol: float = 1e-4
    cg_tol: float = 1e-6
    cg_max_iter: int = 400
    line_search_max: int = 12
    gravity: bool = False
    exact_first: bool = True  # try the exact Hessian, fall back to the SPD projection when CG meets negative curvature
    exact_retry: float = 0.9  # after a fallback, retry the exact Hessian once the residual fell by this factor
    projection: str = "abs"  # SPD projection of element Hessians: 'abs' (|eigenvalue|) or 'clamp' (max(eig, 0))
    cg_graph: bool = True  # on CUDA, run PCG as CUDA-graph blocks of iterations (GraphPCG); same iterates
    # inexact Newton: each PCG solve stops at the Eisenstat-Walker forcing term (at most this, at least cg_tol)
    # instead of cg_tol; 0 = every solve to cg_tol
    cg_forcing: float = 0.1
    adjoint_tol: float = 1e-3  # relative PCG residual of the adjoint solves (physics/config.py)

    @staticmethod
    def from_config(cfg) -> "SolverOptions":
        d = SolverOptions()
        return SolverOptions(newton_iters=int(cfg.newton_iters), newton_tol=float(cfg.newton_tol),
                             cg_tol=float(getattr(cfg, "cg_tol", d.cg_tol)),
                             cg_max_iter=int(getattr(cfg, "cg_max_iter", d.cg_max_iter)),
                             line_search_max=int(getattr(cfg, "line_search_max", d.line_search_max)),
                             gravity=bool(cfg.gravity),
                             exact_first=bool(getattr(cfg, "exact_hessian_first", d.exact_first)),
                             exact_retry=float(getattr(cfg, "exact_retry", d.exact_retry)),
                             projection=str(getattr(cfg, "hessian_projection", d.projection)),
                             cg_graph=bool(getattr(cfg, "cg_cuda_graph", d.cg_graph)),
                             cg_forcing=float(getattr(cfg, "cg_forcing", d.cg_forcing)),
                             adjoint_tol=float(getattr(cfg, "adjoint_tol", d.adjoint_tol)))


class System:
    """A tet mesh with lumped masses, a fixed Dirichlet vertex set and its free-dof CSR pattern."""

    def __init__(self, rest: np.ndarray, tets: np.ndarray, boundary: np.ndarray, density: float = 1000.0,
                 nu: float = 0.4, device="cpu"):
        self.el = fem.Elements(rest, tets, nu, device)
        self.device = self.el.torch_device
        dev = self.device
        self.rest = torch.as_tensor(np.asarray(rest, np.float64), device=dev)
        self.tets = self.el.tets
        self.n_verts, self.n_tets = self.el.n_verts, self.el.n_tets
        self.mass = self.el.lumped_mass(float(density))
        bidx = np.asarray(boundary, np.int64).reshape(-1)
        if len(np.unique(bidx)) != len(bidx) or (len(bidx) and (bidx.min() < 0 or bidx.max() >= self.n_verts)):
            raise ValueError("boundary vertex indices must be unique and in range")
        bmask = np.zeros(self.n_verts, bool)
        bmask[bidx] = True
        self.boundary_np = bidx  # in the caller's order: boundary trajectories follow it
        self.free_np = np.nonzero(~bmask)[0]
        self.boundary = torch.as_tensor(self.boundary_np, device=dev)
        self.free = torch.as_tensor(self.free_np, device=dev)
        self.n_free = len(self.free_np)
        p = np.asarray(rest, np.float64)[np.asarray(tets)]
        self.edge_length = float(np.mean([np.linalg.norm(p[:, a] - p[:, b], axis=1).mean()
                                          for a, b in ((0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3))]))
        self._build_pattern(np.asarray(tets, np.int64), bmask)

    def _build_pattern(self, tets: np.ndarray, bmask: np.ndarray) -> None:
        nf = self.n_free
        free_of = -np.ones(self.n_verts, np.int64)
        free_of[self.free_np] = np.arange(nf)
        fo = free_of[tets]  # (M, 4)
        ra = np.repeat(fo, 4, axis=1)  # block (a, b) -> k = 4a + b
        cb = np.tile(fo, (1, 4))
        valid = ((ra >= 0) & (cb >= 0)).reshape(-1)
        keys = (ra * max(nf, 1) + cb).reshape(-1)[valid]
        diag_keys = np.arange(nf, dtype=np.int64) * (nf + 1)
        ukeys, inv = np.unique(np.concatenate([keys, diag_keys]), return_inverse=True)
        nb = len(ukeys)
        br, bc = ukeys // max(nf, 1), ukeys % max(nf, 1)
        counts = np.bincount(br, minlength=nf)
        bptr = np.concatenate([[0], np.cumsum(counts)])
        rank = np.arange(nb) - bptr[br]
        # scalar CSR position of entry (block b, i, j): 9 bptr[r] + 3 i n_r + 3 rank + j
        i = np.arange(3)[None, :, None]
        j = np.arange(3)[None, None, :]
        pos = 9 * bptr[br][:, None, None] + 3 * i * counts[br][:, None, None] + 3 * rank[:, None, None] + j
        perm = np.empty(9 * nb, np.int64)
        perm[pos.reshape(-1)] = np.arange(9 * nb)  # csr_vals = block_vals.flat[perm]
        crow = np.zeros(3 * nf + 1, np.int64)
        starts = (9 * bptr[:-1][:, None] + 3 * np.arange(3)[None, :] * counts[:, None]).reshape(-1)
        crow[:-1] = starts
        crow[-1] = 9 * nb
        col = np.empty(9 * nb, np.int64)
        col[pos.reshape(-1)] = (3 * bc[:, None, None] + j + 0 * i).reshape(-1)
        dev = self.device
        self._valid = torch.as_tensor(np.nonzero(valid)[0], device=dev)
        self._block_of = torch.as_tensor(inv[:len(keys)], device=dev)
        self._diag_block = torch.as_tensor(inv[len(keys):], device=dev)
        self._perm = torch.as_tensor(perm, device=dev)
        self._crow = torch.as_tensor(crow, device=dev)
        self._col = torch.as_tensor(col, device=dev)
        self.n_blocks = nb
        self._pcg_cache: dict = {}  # GraphPCG of this pattern (CUDA)

    # -- potential ------------------------------------------------------------------------
    def x_tilde(self, x: torch.Tensor, v: torch.Tensor, h: float, gravity: bool) -> torch.Tensor:
        """Inertial prediction x + h v (+ h^2 g)."""
        xt = x + h * v
        if gravity:
            xt = xt + h * h * torch.tensor(GRAVITY, dtype=x.dtype, device=x.device)
        return xt

    def potential(self, x, x_tilde, youngs, h, hess_mode=fem.HESS_NONE):
        """(Phi, grad Phi (N, 3) zero on boundary, per-tet grads (M,4,3), Hessian blocks or None)."""
        e, ge, He = self.el.evaluate(x, youngs, hess_mode)
        d = (x - x_tilde)[self.free]
        mf = self.mass[self.free]
        phi = 0.5 / (h * h) * (mf[:, None] * d * d).sum() + e.sum()
        g = self.el.scatter_grad(ge)
        g[self.boundary] = 0
        g[self.free] += (mf / (h * h))[:, None] * d
        return phi, g, ge, He

    def matrix(self, He: torch.Tensor, h: float):
        """(CSR free-dof Hessian incl. M/h^2, (Nf, 3, 3) inverse diagonal blocks) from tet blocks."""
        blocks = torch.zeros(self.n_blocks, 9, dtype=torch.float64, device=self.device)
        src = He.reshape(-1, 9).index_select(0, self._valid)
        blocks.index_add_(0, self._block_of, src)
        mh = (self.mass[self.free] / (h * h))
        diag = blocks.index_select(0, self._diag_block)  # (Nf, 9)
        diag[:, [0, 4, 8]] += mh[:, None]
        blocks[self._diag_block] = diag
        vals = blocks.reshape(-1).index_select(0, self._perm)
        Dinv = inv3(diag.reshape(-1, 3, 3))
        return CSR(self._crow, self._col, vals, 3 * self.n_free, self._pcg_cache), Dinv


class CSR:
    """Symmetric CSR matrix on torch tensors; ``A @ p`` runs scipy on CPU (zero-copy numpy views;
    torch's CPU sparse matvec costs ~0.2-0.6 ms per call even for tiny matrices) and torch
    sparse CSR on CUDA."""

    def __init__(self, crow: torch.Tensor, col: torch.Tensor, vals: torch.Tensor, n: int, cache: dict | None = None):
        self.n, self.vals, self.crow, self.col = n, vals, crow, col
        self.cache = cache if cache is not None else {}  # shared by the matrices of one pattern
        if vals.device.type == "cpu":
            import scipy.sparse as sp

            self._sp = sp.csr_matrix((vals.numpy(), col.numpy(), crow.numpy()), shape=(n, n))
            self._t = None
        else:
            self._sp = None
            self._t = torch.sparse_csr_tensor(crow, col, vals, (n, n), check_invariants=False)

    def __matmul__(self, p: torch.Tensor) -> torch.Tensor:
        if self._sp is not None:
            return torch.from_numpy(self._sp @ p.detach().numpy())
        return (self._t @ p[:, None])[:, 0]

    def dense(self) -> torch.Tensor:
        """Dense copy (tests, small systems only)."""
        if self._sp is not None:
            return torch.from_numpy(self._sp.toarray())
        return self._t.to_dense()


def inv3(A: torch.Tensor) -> torch.Tensor:
    """Batched 3x3 inverse by the adjugate (torch.linalg.inv is ~100x slower for small CPU batches)."""
    a, b, c = A[:, 0, 0], A[:, 0, 1], A[:, 0, 2]
    d, e, f = A[:, 1, 0], A[:, 1, 1], A[:, 1, 2]
    g, h, i = A[:, 2, 0], A[:, 2, 1], A[:, 2, 2]
    co = torch.stack([e * i - f * h, c * h - b * i, b * f - c * e,
                      f * g - d * i, a * i - c * g, c * d - a * f,
                      d * h - e * g, b * g - a * h, a * e - b * d], -1).reshape(-1, 3, 3)
    det = a * co[:, 0, 0] + b * co[:, 1, 0] + c * co[:, 2, 0]
    return co / det[:, None, None]


def _dot(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Inner product as mul + sum: torch.dot goes to threaded BLAS, 10^3-10^4x slower on a loaded CPU."""
    return (a * b).sum()


def pcg(A, Dinv: torch.Tensor, b: torch.Tensor, tol: float, max_iter: int, graph: bool = True):
    """Block-Jacobi PCG for A x = b (b: (Nf, 3)); returns (x, iterations, relative residual, ok).

    On CUDA with ``graph`` the iterations run as GraphPCG's CUDA-graph blocks (the same
    iterates, without a host sync per iteration); elsewhere one host-checked loop.
    """
    n = b.shape[0]
    bf = b.reshape(-1)
    if n and graph and Dinv.device.type == "cuda" and not A.cache.get("graph_failed"):
        loop = A.cache.get("graph")
        if loop is None:
            loop = A.cache["graph"] = GraphPCG(A.crow, A.col, A.n, Dinv.device, Dinv.dtype)
        x, it, rel, ok = loop.solve(A.vals, Dinv, bf, tol, max_iter)
        if loop.graph_error is not None:
            A.cache["graph_failed"] = loop.graph_error  # the host-checked loop from now on
        return x.reshape(n, 3), it, rel, ok
    bnorm = float(torch.linalg.vector_norm(bf))
    x = torch.zeros_like(bf)
    if bnorm == 0.0 or n == 0:
        return x.reshape(n, 3), 0, 0.0, True

    if Dinv.device.type == "cpu":  # scipy block-diagonal matvec: ~5x faster than a torch bmm of 3x3s on CPU
        import scipy.sparse as sp

        P = sp.bsr_matrix((Dinv.numpy(), np.arange(n), np.arange(n + 1)), shape=(3 * n, 3 * n))

        def prec(r):
            return torch.from_numpy(P @ r.numpy())
    else:
        def prec(r):
            return (Dinv @ r.reshape(n, 3, 1)).reshape(-1)

    r = bf.clone()
    z = prec(r)
    p = z.clone()
    rz = _dot(r, z)
    it, rel, ok = 0, 1.0, True
    for it in range(1, max_iter + 1):
        Ap = A @ p
        pAp = _dot(p, Ap)
        if not float(pAp) > 0:  # negative curvature: indefinite matrix
            ok = False
            if it == 1:
                x = z  # no curvature information: preconditioned residual direction
            break
        alpha = rz / pAp
        x = x + alpha * p
        r = r - alpha * Ap
        rel = float(torch.linalg.vector_norm(r)) / bnorm
        if rel <= tol:
            break
        z = prec(r)
        rz_new = _dot(r, z)
        p = z + (rz_new / rz) * p
        rz = rz_new
    return x.reshape(n, 3), it, rel, ok


class GraphPCG:
    """pcg's iterations on fixed buffers of one CSR pattern, ``block`` at a time with the tests on the device.

    An iteration that meets the tolerance, negative curvature or ``max_iter`` freezes the state
    (zero steps after it), so reading it back once per block gives pcg's iterates, count and
    residual.  On CUDA a block is captured once as a CUDA graph and replayed for every solve
    (~20 kernel launches per iteration become one replay per block); where capture fails the
    block runs eagerly (``graph_error`` says why).  On CPU it runs eagerly (tests).
    """

    def __init__(self, crow: torch.Tensor, col: torch.Tensor, n: int, device, dtype=torch.float64, block: int = 16):
        f = dict(device=device, dtype=dtype)
        self.n, self.block, self.device = n, int(block), torch.device(device)
        self.vals = torch.zeros(col.shape[0], **f)
        self.A = torch.sparse_csr_tensor(crow, col, self.vals, (n, n), check_invariants=False)
        self.Dinv = torch.zeros(n // 3, 3, 3, **f)
        self.x, self.r, self.z, self.p = (torch.zeros(n, **f) for _ in range(4))
        self.rz, self.rel, self.bnorm, self.tol = (torch.zeros((), **f) for _ in range(4))
        self.active = torch.zeros((), dtype=torch.bool, device=device)
        self.indefinite = torch.zeros_like(self.active)
        self.steps, self.count, self.max_iter = (torch.zeros((), dtype=torch.long, device=device) for _ in range(3))
        self.graph, self.graph_error = None, None

    def _prec(self, r: torch.Tensor) -> torch.Tensor:
        """Block-Jacobi preconditioner as elementwise 3x3 products."""
        return (self.Dinv * r.view(-1, 1, 3)).sum(-1).reshape(-1)

    def _iteration(self) -> None:
        """One PCG iteration, in place; a no-op once inactive (``active`` already holds count < max_iter)."""
        act = self.active
        Ap = (self.A @ self.p[:, None])[:, 0]
        pAp = _dot(self.p, Ap)
        bad = act & ~(pAp > 0)
        self.x.copy_(torch.where(bad & (self.count == 0), self.z, self.x))  # no curvature yet: use z
        self.indefinite.logical_or_(bad)
        act = act & ~bad
        alpha = torch.where(act, self.rz / torch.where(act, pAp, torch.ones_like(pAp)), torch.zeros_like(pAp))
        self.x.add_(alpha * self.p)
        self.r.sub_(alpha * Ap)
        self.rel.copy_(torch.where(act, torch.linalg.vector_norm(self.r) / self.bnorm, self.rel))
        self.steps.add_(act.long())
        self.count.add_(1)
        act = act & (self.rel > self.tol)
        z = self._prec(self.r)
        rz_new = _dot(self.r, z)
        self.p.copy_(torch.where(act, z + (rz_new / torch.where(act, self.rz, torch.ones_like(pAp))) * self.p, self.p))
        self.rz.copy_(torch.where(act, rz_new, self.rz))
        self.active.copy_(act & (self.count < self.max_iter))

    def _run_block(self) -> None:
        """``block`` iterations: a graph replay on CUDA (captured on first use), else eager."""
        if self.device.type == "cuda" and self.graph is None and self.graph_error is None:
            saved = [t.clone() for t in self._state()]
            try:
                side = torch.cuda.Stream(self.device)
                side.wait_stream(torch.cuda.current_stream(self.device))
                with torch.cuda.stream(side):  # warm-up (library handles, workspaces) off the capture
                    for _ in range(2):
                        self._iteration()
                torch.cuda.current_stream(self.device).wait_stream(side)
                for t, s in zip(self._state(), saved):
                    t.copy_(s)
                g = torch.cuda.CUDAGraph()
                with torch.cuda.graph(g):
                    for _ in range(self.block):
                        self._iteration()
                self.graph = g
            except Exception as e:  # capture unsupported here: eager blocks, same arithmetic
                self.graph_error = f"{type(e).__name__}: {e}"
                for t, s in zip(self._state(), saved):
                    t.copy_(s)
        if self.graph is not None:
            self.graph.replay()
        else:
            for _ in range(self.block):
                self._iteration()

    def _state(self):
        return (self.x, self.r, self.z, self.p, self.rz, self.rel, self.active, self.indefinite, self.steps,
                self.count)

    def solve(self, vals: torch.Tensor, Dinv: torch.Tensor, b: torch.Tensor, tol: float, max_iter: int):
        """(x (n,), iterations, relative residual, ok) of A(vals) x = b, as pcg."""
        self.vals.copy_(vals)
        self.Dinv.copy_(Dinv)
        self.r.copy_(b)
        self.bnorm.copy_(torch.linalg.vector_norm(b))
        if float(self.bnorm) == 0.0:
            return torch.zeros_like(b), 0, 0.0, True
        self.x.zero_()
        self.z.copy_(self._prec(self.r))
        self.p.copy_(self.z)
        self.rz.copy_(_dot(self.r, self.z))
        self.rel.fill_(1.0)
        self.tol.fill_(tol)
        self.max_iter.fill_(int(max_iter))
        self.steps.zero_()
        self.count.zero_()
        self.indefinite.zero_()
        self.active.fill_(max_iter > 0)
        for _ in range(-(-max(0, int(max_iter)) // self.block)):
            self._run_block()
            if not bool(self.active):
                break
        ok = not bool(self.indefinite)
        return self.x.clone(), int(self.steps) + (0 if ok else 1), float(self.rel), ok


def forcing_term(opt: SolverOptions, residual: float, prev_residual: float | None, prev_eta: float | None) -> float:
    """Relative PCG tolerance of a Newton iteration (Eisenstat & Walker 1996 choice 2, Kelley's safeguards).

    ``eta = 0.9 (r_k / r_{k-1})^2`` follows the Newton convergence rate (loose while far from the solution, tight
    as it converges quadratically), kept above 0.9 eta_{k-1}^2 where that is > 0.1, and above
    ``0.5 newton_tol / r_k``: no solve is more accurate than reaching the Newton tolerance needs.  Clamped to
    [cg_tol, cg_forcing]; ``cg_forcing`` <= 0 gives cg_tol.
    """
    if opt.cg_forcing <= 0:
        return opt.cg_tol
    if prev_residual is None or prev_eta is None or not prev_residual > 0:
        eta = opt.cg_forcing
    else:
        eta = 0.9 * (residual / prev_residual) ** 2
        if 0.9 * prev_eta * prev_eta > 0.1:
            eta = max(eta, 0.9 * prev_eta * prev_eta)
    eta = max(eta, 0.5 * opt.newton_tol / max(residual, 1e-300))
    return float(min(opt.cg_forcing, max(opt.cg_tol, eta)))


@dataclass
class StepInfo:
    newton_iters: int = 0
    cg_iters: int = 0
    residual: float = 0.0
    converged: bool = False
    line_search_fail: int = 0
    projected: int = 0
    trace: list = field(default_factory=list)  # (residual, step length alpha, CG iterations, exact Hessian)


def newton_step(sys: System, x_n, v_n, b_next, youngs, h: float, opt: SolverOptions, guess=None):
    """One backward-Euler step: (x_{n+1} (N, 3), StepInfo).  ``b_next``: boundary positions (Nb, 3).

    The start is whichever of x_tilde and the ``guess`` (one (N, 3) or a list) has the lowest Phi.
    """
    xt = sys.x_tilde(x_n, v_n, h, opt.gravity)
    f_ref = float(sys.mass.mean()) * sys.edge_length / (h * h)
    if guess is None:
        cands = [xt]
    elif isinstance(guess, (list, tuple)):
        cands = [xt, *guess]
    else:
        cands = [xt, guess]
    best, best_phi = None, None
    for c in cands:
        c = c.clone()
        c[sys.boundary] = b_next
        phi = float(sys.potential(c, xt, youngs, h)[0])
        if best is None or phi < best_phi:
            best, best_phi = c, phi
    x = best
    info = StepInfo()
    if sys.n_free == 0:
        info.converged = True
        return x, info
    exact, fallback_at = opt.exact_first, 0.0
    proj = fem.HESS_ABS if opt.projection == "abs" else fem.HESS_PROJECTED
    prev_res = eta = None
    for it in range(opt.newton_iters + 1):
        mode = (fem.HESS_EXACT if exact else proj) if it < opt.newton_iters else fem.HESS_NONE
        phi, g, _, He = sys.potential(x, xt, youngs, h, mode)
        gf = g[sys.free]
        info.residual = float(gf.abs().max()) / f_ref
        if not np.isfinite(info.residual):
            raise FloatingPointError("non-finite residual in the Newton solve")
        if info.residual <= opt.newton_tol:
            info.converged = True
            break
        if opt.exact_first and not exact and info.residual < opt.exact_retry * fallback_at:
            exact = True  # near the solution the exact Hessian is usually SPD again: quadratic convergence
            phi, g, _, He = sys.potential(x, xt, youngs, h, fem.HESS_EXACT)
            gf = g[sys.free]
        if it == opt.newton_iters:
            break
        A, Dinv = sys.matrix(He, h)
        eta = forcing_term(opt, info.residual, prev_res, eta)
        prev_res = info.residual
        dx, cg_it, _, ok = pcg(A, Dinv, -gf, eta, opt.cg_max_iter, opt.cg_graph)
        info.cg_iters += cg_it
        slope = float((gf * dx).sum())
        if exact and (not ok or not slope < 0):  # indefinite: projected Hessian for the rest of the step
            exact, fallback_at = False, info.residual
            He = sys.el.evaluate(x, youngs, proj)[2]
            A, Dinv = sys.matrix(He, h)
            dx, cg_it, _, _ = pcg(A, Dinv, -gf, eta, opt.cg_max_iter, opt.cg_graph)
            info.cg_iters += cg_it
            info.projected += 1
            slope = float((gf * dx).sum())
        if not slope < 0:  # not a descent direction (inexact solve): preconditioned gradient
            dx = -(Dinv @ gf[..., None])[..., 0]
            slope = float((gf * dx).sum())
        phi0, alpha = float(phi), 1.0
        for _ in range(opt.line_search_max):
            xn = x.clone()
            xn[sys.free] += alpha * dx
            phin = float(sys.potential(xn, xt, youngs, h)[0])
            if phin <= phi0 + 1e-4 * alpha * slope or phin - phi0 <= 1e-13 * abs(phi0):
                break
            alpha *= 0.5
        else:
            info.line_search_fail += 1
        x = xn
        info.newton_iters += 1
        info.trace.append((info.residual, alpha, cg_it, exact))
    return x, info


@dataclass
class SimResult:
    frames: torch.Tensor  # (T, N, 3) positions at each frame
    steps: list = field(default_factory=list)  # x_{n+1} after every step
    step_frame: list = field(default_factory=list)  # frame index a step ends, or -1
    h: float = 0.0
    stats: dict = field(default_factory=dict)


def simulate(sys: System, state0, boundary_traj, youngs, opt: SolverOptions, dt: float, substeps: int = 1,
             guess_traj=None, keep_steps: bool = False, ctx=None, warm_traj=None) -> SimResult:
    """Roll out frames from state0 = (x0 (N,3), v0 (N,3)) with boundary_traj (T, Nb, 3) per frame.

    Frame 0 is x0; substep boundaries interpolate linearly between frames, as do guesses
    from ``guess_traj`` (T, N, 3, e.g. the skinned tet vertices) and ``warm_traj`` (T, N, 3, e.g. a
    simulation of the same clip with other Young's moduli: each step then also tries its state at that
    time plus the current offset from it, which roughly halves the Newton iterations).  Returns SimResult.
    """
    t0 = time.perf_counter()
    dev = sys.device
    x = torch.as_tensor(state0[0], dtype=torch.float64, device=dev).clone()
    v = torch.as_tensor(state0[1], dtype=torch.float64, device=dev).clone()
    B = torch.as_tensor(boundary_traj, dtype=torch.float64, device=dev)
    G = None if guess_traj is None else torch.as_tensor(guess_traj, dtype=torch.float64, device=dev)
    W = None if warm_traj is None else torch.as_tensor(warm_traj, dtype=torch.float64, device=dev)
    E = torch.as_tensor(youngs, dtype=torch.float64, device=dev)
    T = int(B.shape[0])
    S = max(1, int(substeps))
    h = dt / S
    x[sys.boundary] = B[0]
    frames = [x.clone()]
    res = SimResult(frames=None, h=h)
    newton, cg, worst, unconv, lsf = 0, 0, 0.0, 0, 0
    check = getattr(ctx, "check_cancel", None)
    for f in range(1, T):
        if check is not None:
            check()
        for s in range(1, S + 1):
            a = s / S
            b = (1 - a) * B[f - 1] + a * B[f]
            guess = []
            a0 = (s - 1) / S
            for g, both in ((G, True), (W, False)):
                if g is not None:
                    # (the target itself and) the target plus the current offset from the previous target
                    g_prev = (1 - a0) * g[f - 1] + a0 * g[f]
                    g_next = (1 - a) * g[f - 1] + a * g[f]
                    guess += [g_next, g_next + (x - g_prev)] if both else [g_next + (x - g_prev)]
            xn, info = newton_step(sys, x, v, b, E, h, opt, guess or None)
            v = (xn - x) / h
            x = xn
            newton += info.newton_iters
            cg += info.cg_iters
            worst = max(worst, info.residual)
            unconv += int(not info.converged)
            lsf += info.line_search_fail
            if keep_steps:
                res.steps.append(x)
                res.step_frame.append(f if s == S else -1)
        frames.append(x.clone())
    res.frames = torch.stack(frames)
    n_steps = max(1, (T - 1) * S)
    res.stats = {"steps": (T - 1) * S, "newton_iters": newton, "cg_iters": cg,
                 "newton_per_step": newton / n_steps, "max_residual": worst, "unconverged_steps": unconv,
                 "line_search_failures": lsf, "seconds": time.perf_counter() - t0}
    return res
