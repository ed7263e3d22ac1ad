"""Differentiable backward-Euler rollout: adjoint of each step's optimality condition.

Each step satisfies, on the free vertices, ``G = M/h^2 (x_{n+1} - x_tilde) + grad Psi(x_{n+1}; E) = 0``
with ``x_tilde = x_n + h v_n`` and ``v_{n+1} = (x_{n+1} - x_n) / h``.  By the implicit
function theorem, with ``a = dL/dx_{n+1} + dL/dv_{n+1} / h`` (free dofs) and the *exact*
(unprojected) Hessian ``H = M/h^2 + d2Psi/dx2``:

    H lam = a,   dL/dx_tilde = M/h^2 lam,
    dL/dx_n += dL/dx_tilde - dL/dv_{n+1} / h,   dL/dv_n = h dL/dx_tilde,
    dL/dlog E_e = -lam . dg_e/dlog E_e = -lam_e . g_e      (Psi is linear in E).

The per-tet nodal gradients g_e come from the same Warp element kernel as the forward
pass (fem.element_kernel).  Boundary (Dirichlet) positions are treated as constants.
When PCG meets negative curvature on the exact Hessian (possible for strongly
compressed tets) the step falls back to the projected Hessian and counts it in
``stats['adjoint_projected_steps']``.  Gradients are exact only up to the Newton
tolerance of the forward solves.
"""
from __future__ import annotations

import torch

from . import fem
from .solver import SimResult, SolverOptions, System, pcg, simulate


class _Rollout(torch.autograd.Function):
    @staticmethod
    def forward(ctx, log_youngs, x0, v0, system, boundary_traj, opt, dt, substeps, guess_traj, stats, job_ctx,
                warm_traj):
        E = torch.exp(log_youngs.detach().to(system.device, torch.float64))
        res: SimResult = simulate(system, (x0.detach(), v0.detach()), boundary_traj, E, opt, dt, substeps,
                                  guess_traj, keep_steps=True, ctx=job_ctx, warm_traj=warm_traj)
        stats.update(res.stats)
        ctx.system, ctx.opt, ctx.h, ctx.E = system, opt, res.h, E
        ctx.steps, ctx.step_frame, ctx.stats, ctx.job_ctx = res.steps, res.step_frame, stats, job_ctx
        ctx.in_dtypes = (log_youngs.dtype, x0.dtype, v0.dtype)
        return res.frames.to(x0.dtype)

    @staticmethod
    def backward(ctx, gX):
        sysm: System = ctx.system
        opt: SolverOptions = ctx.opt
        h, E = ctx.h, ctx.E
        gX = gX.to(torch.float64)
        N, free = sysm.n_verts, sysm.free
        ax = torch.zeros(N, 3, dtype=torch.float64, device=sysm.device)
        av = torch.zeros_like(ax)
        gE = torch.zeros(sysm.n_tets, dtype=torch.float64, device=sysm.device)
        if not bool(torch.isfinite(gX).all()):  # non-finite in, non-finite out: never masked to a zero gradient
            nan = torch.full((N, 3), float("nan"), dtype=torch.float64, device=sysm.device)
            dt_E, dt_x, dt_v = ctx.in_dtypes
            return (torch.full_like(gE, float("nan")).to(dt_E), nan.to(dt_x), nan.clone().to(dt_v)) + (None,) * 9
        mh = (sysm.mass[free] / (h * h))[:, None]
        cg_total, projected, solved = 0, 0, 0
        check = getattr(ctx.job_ctx, "check_cancel", None)
        tol = opt.adjoint_tol  # relative PCG residual of each adjoint solve (physics/config.py)
        max_iter = max(opt.cg_max_iter, 1000)
        for n in range(len(ctx.steps) - 1, -1, -1):
            if check is not None and n % 8 == 0:
                check()
            f = ctx.step_frame[n]
            if f >= 0:
                ax = ax + gX[f]
            a = (ax + av / h)[free]
            xs = ctx.steps[n]
            lam = None
            if float(a.abs().max()) > 0:
                _, ge, He = sysm.el.evaluate(xs, E, fem.HESS_EXACT)
                A, Dinv = sysm.matrix(He, h)
                lam, it, rel, ok = pcg(A, Dinv, a, tol, max_iter, opt.cg_graph)
                cg_total += it
                solved += 1
                if not ok or rel > max(1e-4, tol):  # unconverged (negative curvature on the exact Hessian)
                    _, ge, He = sysm.el.evaluate(xs, E, fem.HESS_PROJECTED)
                    A, Dinv = sysm.matrix(He, h)
                    lam, it, rel, ok = pcg(A, Dinv, a, tol, max_iter, opt.cg_graph)
                    cg_total += it
                    projected += 1
                lam_full = torch.zeros(N, 3, dtype=torch.float64, device=sysm.device)
                lam_full[free] = lam
                gE -= (lam_full[sysm.tets] * ge).sum((1, 2))
                xt_bar = mh * lam
            else:
                xt_bar = torch.zeros_like(a)
            ax_new = torch.zeros_like(ax)
            av_new = torch.zeros_like(av)
            ax_new[free] = xt_bar - av[free] / h
            av_new[free] = h * xt_bar
            ax, av = ax_new, av_new
        gx0 = ax + gX[0]
        gx0[sysm.boundary] = 0  # frame 0 takes the prescribed boundary positions
        ctx.stats["adjoint_cg_iters"] = cg_total
        ctx.stats["adjoint_projected_steps"] = projected
        ctx.stats["adjoint_steps"] = solved
        dt_E, dt_x, dt_v = ctx.in_dtypes
        return (gE.to(dt_E), gx0.to(dt_x), av.to(dt_v)) + (None,) * 9


def rollout(system: System, log_youngs: torch.Tensor, x0: torch.Tensor, v0: torch.Tensor, boundary_traj,
            opt: SolverOptions, dt: float, substeps: int = 1, guess_traj=None, stats: dict | None = None,
            ctx=None, warm_traj=None) -> torch.Tensor:
    """Differentiable (T, N, 3) trajectory w.r.t. per-tet log E (M,), x0 (N, 3) and v0 (N, 3).

    ``guess_traj`` and ``warm_traj`` are Newton starts (solver.simulate).  ``stats`` (a dict) receives the
    forward solver statistics and, after backward, the adjoint CG iteration count and the number of steps
    whose adjoint system was solved.  ``ctx`` (a JobContext) is checked for cancel every frame.
    """
    stats = {} if stats is None else stats
    return _Rollout.apply(log_youngs, x0, v0, system, boundary_traj, opt, dt, substeps, guess_traj, stats, ctx,
                          warm_traj)
