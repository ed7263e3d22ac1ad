"""Stage 2: FEM soft-tissue refinement of a stage-1 motion, with per-cluster material fitting.

``refine`` tetrahedralises the mesh, embeds the surface, pins the tet vertices nearest each
bone to that joint's stage-1 transform, simulates the rest by backward Euler (solver.py)
and fits one log Young's modulus per cluster (tets by nearest bone) with Adam on the
caller's loss of the embedded surface trajectory, using adjoint gradients (adjoint.py).
Coarse to fine: first one common E for the whole body, by a 1-D search of forward
simulations in steps of ``global_search_factor`` (Adam's steps of ``fit_lr`` in log E
would take tens of iterations to move E by that much); then level 0 has one cluster per
bone; every further level splits each
cluster in two by the plane through its centroid normal to its principal axis
(clusters under ``2 * min_cluster_tets`` tets stay whole), children inheriting log E.  A level stops at a plateau
(``fit_patience``, ``fit_min_gain``) or, sooner, when its gradient is too small to reach one
(``fit_gradient_stop``).  Each simulation after the first starts its Newton solves from the one before
(``warm_start``: about a third fewer Newton iterations); the report counts the work (forward simulations, adjoint
solves, Newton iterations per step, PCG iterations per Newton step and per adjoint step).

The loss is any callable ``loss(vertices (T, V, 3) torch, frame_index (T,) long)``
returning a scalar tensor or a tuple whose first item is that scalar (fit.losses.VertexLoss).
The best trajectory's displacement from skinning is first scaled down wherever it would move a
vertex across the input view's silhouette contour (guard.silhouette_hold, ``silhouette_hold``:
the frames pin that contour down, and stage 1 fitted it). The simulation has no contact
handling, so the trajectory then goes through the guard (guard.revert_where): its displacement
from skinning is removed, with a fade, wherever it makes self-intersections that skinning does
not have (``crossing_guard``); with the hold, on the faces at every input-view pixel whose
silhouette still differs from skinning's, until none does (a frame that still does after the
last round becomes skinning's), so stage 2 leaves the input view's outline exactly as stage 1
fitted it; and with ``shading_hold`` (rgb term on), on the faces at the pixels whose colour
error grew most wherever a frame's summed colour error against the video exceeds skinning's.
The loss is re-evaluated after each.
The report says whether the best physics trajectory beats pure skinning (``improved``): either
its blend-zone triangle-area distortion (metrics.py, faces near the rig's joints) is lower,
self-intersections (every ``keep_check_every``-th frame) are no more frequent and its loss is
at most ``keep_loss_tolerance`` higher (reducing skinning artifacts near joints at an equal fit
is the point of this stage), or its loss is at least ``keep_loss_gain`` lower (motion that
skinning cannot show; a barely lower loss alone is not enough, ``better_fit`` says whether it
is lower at all); and either way its silhouettes' IoU with the reference masks (the input view)
is not below skinning's by more than ``keep_iou_drop``.
When it is not, the caller keeps stage 1 (pipeline's 'if_better' policy).
"""
from __future__ import annotations

import math
import time

import numpy as np
import torch

from .. import kinematics as kin
from ..device import torch_device
from ..errors import InputError
from ..records import VertexMotion
from . import boundary as bnd
from . import tets as tetmod
from .adjoint import rollout
from .solver import SolverOptions, System, newton_step


def loss_value(loss_fn, vertices: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
    """Scalar loss from a callable returning a scalar or (scalar, terms)."""
    out = loss_fn(vertices, frame_index)
    if isinstance(out, (tuple, list)):
        out = out[0]
    return out


def split_clusters(labels: np.ndarray, centroids: np.ndarray, min_tets: int) -> tuple[np.ndarray, np.ndarray]:
    """(new labels (M,), parent of each new cluster): each cluster split in two along its principal axis."""
    new = np.empty_like(labels)
    parent = []
    for c in np.unique(labels):
        idx = np.nonzero(labels == c)[0]
        if len(idx) < 2 * max(1, min_tets):
            new[idx] = len(parent)
            parent.append(c)
            continue
        p = centroids[idx] - centroids[idx].mean(0)
        axis = np.linalg.svd(p, full_matrices=False)[2][0]
        side = (p @ axis) > np.median(p @ axis)
        for s in (False, True):
            new[idx[side == s]] = len(parent)
            parent.append(c)
    return new, np.asarray(parent, np.int64)


def bracket_min(f, x0: float, f0: float, step: float, lo: float, hi: float, max_evals: int):
    """(x, f(x), evaluations) lowest of f found by stepping from x0 downhill, then one parabolic step."""
    seen = {round(x0, 12): (x0, f0)}

    def ev(x):
        x = min(hi, max(lo, x))
        k = round(x, 12)
        if k not in seen and len(seen) - 1 < max_evals:
            v = float(f(x))
            seen[k] = (x, v if math.isfinite(v) else math.inf)
        return seen.get(k, (x, math.inf))[1]

    cur, fc = x0, f0
    for d in (step, -step):  # the first direction that descends
        if ev(cur + d) < fc:
            while True:
                nxt = min(hi, max(lo, cur + d))
                fn = ev(nxt)
                if nxt == cur or fn >= fc:
                    break
                cur, fc = nxt, fn
            break
    left, right = seen.get(round(cur - step, 12)), seen.get(round(cur + step, 12))
    if left and right and math.isfinite(left[1] + right[1]):  # vertex of the parabola through the 3 points
        curv = left[1] - 2.0 * fc + right[1]
        if curv > 0:
            ev(cur + 0.5 * step * (left[1] - right[1]) / curv)
    x, v = min(seen.values(), key=lambda p: p[1])
    return x, v, len(seen) - 1


def _validate(mesh, rig, motion, cfg):
    if motion.n_frames < 2:
        raise InputError("motion", f"stage 2 needs at least 2 frames, got {motion.n_frames}")
    if motion.rotations.shape[1] != rig.n_joints:
        raise InputError("motion", f"has {motion.rotations.shape[1]} joints, the rig has {rig.n_joints}")
    if rig.skin_index.shape[0] != mesh.n_vertices:
        raise InputError("rig", f"weights cover {rig.skin_index.shape[0]} vertices, the mesh has {mesh.n_vertices}")
    if not (motion.fps > 0 and math.isfinite(motion.fps)):
        raise InputError("motion", f"fps must be positive, got {motion.fps}")
    if not (0.0 <= cfg.poisson < 0.5):
        raise InputError("stage2.poisson", f"must be in [0, 0.5), got {cfg.poisson}")
    if not (cfg.youngs > 0 and cfg.density > 0):
        raise InputError("stage2", "youngs and density must be positive")
    if cfg.fit_iterations < 0 or cfg.levels < 1:
        raise InputError("stage2", "fit_iterations must be >= 0 and levels >= 1")
    if cfg.global_search < 0 or not cfg.global_search_factor > 1.0:
        raise InputError("stage2", "global_search must be >= 0 and global_search_factor > 1")
    if not (np.all(np.isfinite(motion.rotations)) and np.all(np.isfinite(motion.translations))):
        raise InputError("motion", "has non-finite rotations or translations")


class Scene:
    """Everything stage 2 simulates: tet mesh, embedding, clusters, boundary and skinned targets."""

    def __init__(self, mesh, rig, motion, cfg, device="cpu", tet_mesh=None):
        dev = torch_device(device)
        self.device = dev
        if tet_mesh is None:
            tv, tt = tetmod.tetrahedralize(mesh, cfg.edge_length_fac, max_faces=cfg.max_faces, envelope=cfg.envelope)
        else:
            tv, tt = (np.asarray(a) for a in tet_mesh)
        self.tet_verts, self.tets = tv.astype(np.float64), tt.astype(np.int64)
        self.tet_index, self.bary = tetmod.embed(mesh.vertices, tv, tt)
        self.skin_index, self.skin_weight = bnd.tet_skin_weights(tv, mesh.vertices, rig, tt)
        self.mats = bnd.skinning_mats(rig, motion, dev)  # (T, J, 4, 4)
        # simulate at a reference size: elastodynamics is not scale-invariant (E would have to
        # scale with size^2), and assets come in arbitrary units (cm-scale files read as metres)
        diag = float(np.linalg.norm(tv.max(0) - tv.min(0)))
        ref = float(getattr(cfg, "reference_size", 0.0))
        self.scale = ref / max(diag, 1e-12) if ref > 0 else 1.0
        k = self.scale
        self.x_skin = k * bnd.skinned(tv, self.skin_index, self.skin_weight, self.mats)  # (T, N, 3), sim units
        self.tet_joint = bnd.tet_clusters(tv, tt, rig)
        self.b_idx, self.b_joint = bnd.boundary_vertices(tv, tt, rig, self.tet_joint, cfg.boundary_frac)
        b_traj, rigid = bnd.follow_targets(tv[self.b_idx], self.b_joint, self.skin_index[self.b_idx],
                                           self.skin_weight[self.b_idx], self.mats, self.x_skin[:, self.b_idx] / k,
                                           cfg.boundary_min_weight)
        self.b_traj = k * b_traj  # (T, Nb, 3), sim units
        self.b_rigid_fraction = float(rigid.float().mean()) if len(self.b_idx) else 1.0
        self.system = System(tv * k, tt, self.b_idx, cfg.density, cfg.poisson, dev)
        self.dt = 1.0 / float(motion.fps)
        xs = self.x_skin
        self.v0 = (xs[1] - xs[0]) / self.dt
        self.x0, self.relax_info = self.relax(xs[0], cfg)
        self._emb_tets = torch.as_tensor(tt, device=dev)
        self._emb_index = torch.as_tensor(self.tet_index, device=dev)
        self._emb_bary = torch.as_tensor(self.bary, dtype=torch.float64, device=dev)
        self.surface_mode = cfg.surface
        self.y_skin = torch.as_tensor(kin.motion_vertices(rig, motion, mesh.vertices, device=str(dev)),
                                      device=dev, dtype=torch.float64)  # (T, V, 3) world units

    def relax(self, x: torch.Tensor, cfg, steps: int = 8):
        """Frame-0 state: the skinned tet vertices relaxed towards static equilibrium.

        Skinning can invert tets (bridged gaps, blend zones); ``steps`` proximal steps (backward
        Euler from rest velocity, time step 1/fps, initial E) remove most of that before the
        clip starts.  With uniform E the static equilibrium does not depend on E's scale; x0 is
        treated as a constant by the adjoint.
        """
        opt = SolverOptions.from_config(cfg)
        E = torch.full((self.system.n_tets,), float(cfg.youngs), dtype=torch.float64, device=self.device)
        zero = torch.zeros_like(x)
        b0 = self.b_traj[0]
        info = None
        for _ in range(max(0, steps)):
            x, info = newton_step(self.system, x, zero, b0, E, self.dt, opt)
            if info.newton_iters == 0:
                break
        return x, info

    def surface(self, X: torch.Tensor) -> torch.Tensor:
        """(T, V, 3) surface in world units from tet trajectories (T, N, 3) in sim units.

        'delta' (default): the skinned surface plus the embedded displacement of the simulated
        tets from the skinned tets, so a simulation that reproduces skinning reproduces the
        stage-1 surface exactly and the coarse embedding adds no error of its own (secondary
        motion on top of skinning, as in Complementary Dynamics, Zhang et al. 2020);
        'embedded': the embedded simulated positions themselves.
        """
        if self.surface_mode == "embedded":
            return tetmod.embedded_positions(X, self._emb_tets, self._emb_index, self._emb_bary) / self.scale
        d = tetmod.embedded_positions(X - self.x_skin.to(X.dtype), self._emb_tets, self._emb_index, self._emb_bary)
        return self.y_skin.to(X.dtype) + d / self.scale

    def simulate(self, log_youngs_tet: torch.Tensor, opt: SolverOptions, substeps=1, stats=None, ctx=None,
                 warm=None):
        """(T, N, 3) differentiable tet trajectory for per-tet log E; ``warm``: an earlier one, Newton's start."""
        return rollout(self.system, log_youngs_tet, self.x0, self.v0, self.b_traj, opt, self.dt, substeps,
                       self.x_skin, stats, ctx, warm)


def plateaued(losses: list, patience: int, min_gain: float) -> bool:
    """True when the best of the last ``patience`` losses is not ``min_gain`` (relative) below the best before them.

    ``losses`` are one level's Adam iterations (None = a rejected step); ``patience`` <= 0 or ``min_gain`` <= 0: never.
    """
    vals = [x for x in losses if x is not None and math.isfinite(x)]
    if patience <= 0 or min_gain <= 0 or len(vals) <= patience:
        return False
    before, recent = min(vals[:-patience]), min(vals[-patience:])
    return recent >= before - min_gain * abs(before)


def keep_rule(loss_s2: float, loss_skin: float, artifact_s2: float, artifact_skin: float,
              crossings_s2: float = 0.0, crossings_skin: float = 0.0, iou_s2=None, iou_skin=None,
              loss_tolerance: float = 0.05, loss_gain: float = 0.05, iou_drop: float = 1e-4) -> dict:
    """Whether stage 2's trajectory beats pure skinning (module docstring), from the measured evidence.

    ``improved`` = (fewer artifacts at an equal fit, or a clearly lower loss) and the input view's silhouette IoU
    held.  Crossings need counting only where the blend-zone distortion is lower, the IoU only where the first half
    holds (:meth:`_Refinement.keep`); ``None`` IoUs mean not measured (held).
    """
    fewer_artifacts = (artifact_s2 < artifact_skin and crossings_s2 <= crossings_skin
                       and loss_s2 <= loss_skin * (1.0 + loss_tolerance))
    clearly_better = loss_s2 <= loss_skin * (1.0 - loss_gain)
    silhouette_held = iou_s2 is None or iou_s2 >= iou_skin - iou_drop
    return {"fewer_artifacts": bool(fewer_artifacts), "clearly_better": bool(clearly_better),
            "silhouette_held": bool(silhouette_held), "better_fit": bool(loss_s2 < loss_skin),
            "improved": bool((fewer_artifacts or clearly_better) and silhouette_held)}


class _Refinement:
    """The state of one :func:`refine` run; each method is one named step of it."""

    def __init__(self, mesh, rig, motion, loss_fn, cfg, ctx, device, tet_mesh):
        self.t_start = time.perf_counter()
        _validate(mesh, rig, motion, cfg)
        if ctx is not None:
            ctx.progress("stage2", 0, 0, message="tetrahedralising")
        self.mesh, self.rig, self.motion, self.loss_fn, self.cfg, self.ctx = mesh, rig, motion, loss_fn, cfg, ctx
        self.scene = Scene(mesh, rig, motion, cfg, device, tet_mesh)
        self.dev = self.scene.device
        self.opt = SolverOptions.from_config(cfg)
        self.frame_index = torch.arange(motion.n_frames, device=self.dev)
        self.warnings: list = []
        self.t_setup = time.perf_counter() - self.t_start
        with torch.no_grad():
            self.y_skin = self.scene.y_skin.float()
            self.loss_skin = float(loss_value(loss_fn, self.y_skin, self.frame_index))
        self.labels = np.unique(self.scene.tet_joint, return_inverse=True)[1].reshape(-1)
        self.cent = self.scene.tet_verts[self.scene.tets].mean(1)
        self.lo, self.hi = math.log(cfg.youngs_min), math.log(cfg.youngs_max)
        self.logc = torch.full((self.labels.max() + 1,), math.log(cfg.youngs), dtype=torch.float64, device=self.dev)
        self.history, self.rejected, self.plateau_stops, self.level_starts = [], 0, [], []
        self.first_order_gain, self.gradient_stops = [], []
        self.best = {"loss": math.inf, "Y": None, "logc": None, "labels": None}
        self.sim_stats = {"newton_iters": 0, "steps": 0, "max_residual": 0.0, "unconverged_steps": 0,
                          "adjoint_cg_iters": 0, "sim_seconds": 0.0, "adjoint_projected_steps": 0, "cg_iters": 0,
                          "forward_simulations": 0, "adjoint_solves": 0, "adjoint_steps": 0}
        self.total = cfg.global_search + cfg.levels * cfg.fit_iterations + 1
        self.it_global = self.it_search = 0
        self.level = 0
        self.lr = float(cfg.fit_lr)
        self.budget_hit = False
        self.budget_warning = f"stage 2 stopped at its time budget ({cfg.time_budget_s:g} s)"
        self.last_seconds = {False: 0.0, True: 0.0}  # duration of the last evaluation without / with gradient
        self.search = {"evaluations": 0, "youngs": float(cfg.youngs), "loss": None}
        self.hold = self.guard = None
        self.warm = None  # the last simulation's tet trajectory (cfg.warm_start)

    def progress(self, it, loss, message, losses=None):
        if self.ctx is not None:
            self.ctx.progress("stage2", it, self.total, loss, message=message, losses=losses)

    def over_budget(self, with_grad) -> bool:
        """True when the next evaluation would end past the time budget (judged by the last one)."""
        if self.cfg.time_budget_s <= 0:
            return False
        last = self.last_seconds
        est = last[with_grad] or (2.0 * last[False] if with_grad else 0.0)
        return time.perf_counter() - self.t_start + est > self.cfg.time_budget_s

    def evaluate(self, logc, labels, with_grad):
        """(loss, surface trajectory) of a simulation with per-cluster log E ``logc``; (None, None) if it failed."""
        lab = torch.as_tensor(labels, device=self.dev)
        st = {}
        t0 = time.perf_counter()
        try:
            X = self.scene.simulate(logc[lab], self.opt, self.cfg.substeps, st, self.ctx, self.warm)
            if self.cfg.warm_start and bool(torch.isfinite(X).all()):
                self.warm = X.detach()  # the next simulation's Newton solves start from this one's states
            Y = self.scene.surface(X).to(torch.float32)
            L = loss_value(self.loss_fn, Y, self.frame_index)
            if with_grad and torch.isfinite(L):
                L.backward()
        except FloatingPointError as e:
            self.warnings.append(f"stage 2 solve failed ({e}); step rejected")
            return None, None
        ss = self.sim_stats
        for k in ("newton_iters", "steps", "unconverged_steps", "adjoint_cg_iters", "adjoint_projected_steps",
                  "cg_iters", "adjoint_steps"):
            ss[k] += st.get(k, 0)
        ss["forward_simulations"] += 1
        ss["adjoint_solves"] += int("adjoint_cg_iters" in st)
        ss["max_residual"] = max(ss["max_residual"], st.get("max_residual", 0.0))
        self.last_seconds[with_grad] = time.perf_counter() - t0
        ss["sim_seconds"] += self.last_seconds[with_grad]
        return L, Y

    def offer(self, lv: float, Y, logc, labels) -> None:
        """Keep (loss, trajectory, parameters) as the best when the loss is lower."""
        if lv < self.best["loss"]:
            self.best.update(loss=lv, Y=Y.detach(), logc=logc, labels=labels.copy())

    def search_common_stiffness(self) -> None:
        """1-D search of one E for the whole body (forward simulations only)."""
        cfg = self.cfg
        if cfg.global_search <= 0:
            return

        def common(x):
            if self.over_budget(False):
                self.budget_hit = True
                return math.inf
            with torch.no_grad():
                L, Y = self.evaluate(torch.full_like(self.logc, x), self.labels, False)
            self.it_global += 1
            self.search["evaluations"] += 1
            lv = float(L) if L is not None and torch.isfinite(L) else math.inf
            self.offer(lv, Y, torch.full_like(self.logc, x), self.labels)
            self.progress(self.it_global, lv if math.isfinite(lv) else None,
                          f"common stiffness: E = {math.exp(x):.3g} Pa", {"stage2": lv, "skinning": self.loss_skin})
            return lv

        x0 = float(self.logc[0])
        x, fx, _ = bracket_min(common, x0, common(x0), math.log(cfg.global_search_factor), self.lo, self.hi,
                               cfg.global_search - 1)
        if math.isfinite(fx):
            self.logc = torch.full_like(self.logc, x)
        self.search.update(youngs=math.exp(x), loss=fx if math.isfinite(fx) else None)

    def fit_levels(self) -> None:
        """Adam on per-cluster log E, coarse to fine (each level splits every cluster in two)."""
        cfg = self.cfg
        self.it_search = self.it_global
        for level in range(cfg.levels):
            self.level = level
            if level > 0:
                self.labels, parent = split_clusters(self.labels, self.cent, cfg.min_cluster_tets)
                self.logc = self.logc[torch.as_tensor(parent, device=self.dev)].clone()
            param = self.logc.clone().requires_grad_(True)
            adam = None  # made at the first step: its first construction imports torch._dynamo (seconds, cold)
            start = len(self.history)
            self.level_starts.append(start)
            for _ in range(cfg.fit_iterations):
                if self.over_budget(True):
                    self.budget_hit = True
                    break
                adam = adam or torch.optim.Adam([param], lr=self.lr)
                self.adam_step(adam, param, level)
                if plateaued(self.history[start:], cfg.fit_patience, cfg.fit_min_gain):
                    self.plateau_stops.append(len(self.history) - start)
                    break
                if self.gradient_tiny():
                    self.gradient_stops.append(len(self.history) - start)
                    break
            self.logc = param.detach().clone()
            if self.budget_hit:
                self.warnings.append(self.budget_warning)
                break

    def gradient_tiny(self) -> bool:
        """True (``fit_gradient_stop``) when even ``fit_patience`` steps at the last gradient's first-order rate
        (lr |grad|_1, an Adam sign step) would not lower the loss by ``fit_min_gain``: the plateau rule's verdict,
        ahead of the iterations it would spend finding it."""
        cfg, last = self.cfg, self.history[-1] if self.history else None
        if not (cfg.fit_gradient_stop and cfg.fit_patience > 0 and cfg.fit_min_gain > 0 and last is not None):
            return False
        return cfg.fit_patience * self.first_order_gain[-1] < cfg.fit_min_gain * abs(last)

    def adam_step(self, adam, param, level: int) -> None:
        """One evaluation with gradient and Adam step; a non-finite loss or gradient is rejected and halves lr."""
        adam.zero_grad()
        prev = param.detach().clone()
        L, Y = self.evaluate(param, self.labels, True)
        ok = L is not None and bool(torch.isfinite(L)) and param.grad is not None \
            and bool(torch.isfinite(param.grad).all())
        self.it_global += 1
        if not ok:
            self.rejected += 1
            self.lr *= 0.5
            for g in adam.param_groups:
                g["lr"] = self.lr
            with torch.no_grad():
                param.copy_(prev)
            self.warnings.append(f"stage 2 iteration {self.it_global}: non-finite loss or gradient; step rejected, "
                                 f"lr -> {self.lr:g}")
            self.history.append(None)
            self.progress(self.it_global, None, f"level {level + 1}: step rejected")
            return
        lv = float(L.detach())
        self.history.append(lv)
        self.first_order_gain.append(self.lr * float(param.grad.abs().sum()))  # of Adam's first (sign) step
        self.offer(lv, Y, prev, self.labels)
        self.progress(self.it_global, lv, f"level {level + 1}/{self.cfg.levels}, {len(prev)} clusters",
                      {"stage2": lv, "skinning": self.loss_skin})
        adam.step()
        with torch.no_grad():
            param.clamp_(self.lo, self.hi)

    def evaluate_final(self) -> None:
        """The parameters after the last Adam step are evaluated too, unless no Adam step ran (they are then the
        search's best, already evaluated) or that would overrun the budget."""
        L = None
        adam_ran = self.it_global > self.it_search
        if self.best["Y"] is None or (adam_ran and not self.over_budget(False)):
            with torch.no_grad():
                L, Y = self.evaluate(self.logc, self.labels, False)
        elif adam_ran and not self.budget_hit:
            self.budget_hit = True
            self.warnings.append(self.budget_warning)
        if L is not None and torch.isfinite(L):
            lv = float(L)
            self.history.append(lv)
            self.offer(lv, Y, self.logc.clone(), self.labels)
        self.progress(self.total, self.best["loss"], "done")
        if self.best["Y"] is None:
            raise InputError("stage 2", "every simulation failed (non-finite); check the mesh scale and stage2 "
                                        "settings")

    def adopt(self, Y: np.ndarray, info: dict) -> None:
        """The best trajectory becomes ``Y`` (a guard's output) with its loss, unless the guard kept everything."""
        if info["displacement_kept"] < 1.0:
            Yt = torch.as_tensor(Y, dtype=torch.float32, device=self.dev)
            with torch.no_grad():
                self.best.update(Y=Yt, loss=float(loss_value(self.loss_fn, Yt, self.frame_index)))

    def hold_silhouette(self, y_ref: np.ndarray) -> None:
        """The reference frames pin the input view's silhouette (stage 1 fitted it); physics fills in the rest."""
        cfg, loss_fn, mesh = self.cfg, self.loss_fn, self.mesh
        if not (cfg.silhouette_hold and hasattr(loss_fn, "contour_distance")):
            return
        from .guard import silhouette_hold

        self.progress(self.total, self.best["loss"], "holding the input view's silhouette")
        t0 = time.perf_counter()
        pix_skin, contour = loss_fn.contour_distance(self.y_skin)
        move = np.linalg.norm(loss_fn.pixels(self.best["Y"]) - pix_skin, axis=-1)
        eye = loss_fn.render_cam.position if cfg.hold_keeps_depth and hasattr(loss_fn, "render_cam") else None
        Yh, self.hold = silhouette_hold(self.best["Y"].double().cpu().numpy(), y_ref, move, contour,
                                        mesh.vertices, mesh.faces, cfg.silhouette_margin_px, eye=eye)
        self.adopt(Yh, self.hold)
        self.hold["seconds"] = time.perf_counter() - t0

    def revert_faults(self, y_ref: np.ndarray) -> None:
        """Undo the displacement where it adds crossings (no contact in the solve), still changes the input view's
        outline, or moves a frame's colours away from the video."""
        cfg, loss_fn, y_skin = self.cfg, self.loss_fn, self.y_skin
        faults = {}

        def on_device(poses):
            return torch.as_tensor(poses, dtype=y_skin.dtype, device=y_skin.device)

        if cfg.crossing_guard:
            from .guard import new_crossings

            faults["crossings"] = new_crossings(y_ref, self.mesh.faces)
        if cfg.silhouette_hold and hasattr(loss_fn, "coverage"):
            from .guard import changed_silhouette

            faults["silhouette"] = changed_silhouette(lambda ts, poses: loss_fn.coverage(on_device(poses)), y_ref)
        if cfg.shading_hold and getattr(loss_fn, "use_rgb", False) and hasattr(loss_fn, "shading_error"):
            from .guard import worse_shading

            def shading(ts, poses):
                return loss_fn.shading_error(on_device(poses), self.frame_index[torch.as_tensor(ts, device=self.dev)])

            faults["shading"] = worse_shading(shading, y_ref, cfg.shading_tolerance)
        if not faults:
            return
        from .guard import revert_where

        self.progress(self.total, self.best["loss"],
                      "removing new self-intersections" if "crossings" in faults else "checking the outline")
        t0 = time.perf_counter()
        Yg, self.guard = revert_where(self.best["Y"].double().cpu().numpy(), y_ref, self.mesh.vertices,
                                      self.mesh.faces, faults,
                                      check=self.ctx.check_cancel if self.ctx is not None else None)
        self.adopt(Yg, self.guard)
        self.guard["seconds"] = time.perf_counter() - t0

    def keep(self, y_ref: np.ndarray) -> dict:
        """The evidence for :func:`keep_rule`, measured only where it can change the decision, and the decision."""
        from . import metrics as PM

        cfg, mesh, loss_fn = self.cfg, self.mesh, self.loss_fn
        blend = PM.blend_faces(self.rig, mesh.faces)
        rest = np.asarray(mesh.vertices, np.float64)
        traj_s2 = self.best["Y"].double().cpu().numpy()  # both as fitted (float32)
        ev = {"loss_s2": self.best["loss"], "loss_skin": self.loss_skin,
              "artifact_skin": PM.area_distortion(y_ref, rest, mesh.faces, blend),
              "artifact_s2": PM.area_distortion(traj_s2, rest, mesh.faces, blend)}
        if ev["artifact_s2"] < ev["artifact_skin"]:  # counting crossings costs ~0.1-0.5 s a frame: only if it decides
            ev["crossings_skin"] = PM.mean_self_intersections(y_ref, mesh.faces, cfg.keep_check_every)
            ev["crossings_s2"] = PM.mean_self_intersections(traj_s2, mesh.faces, cfg.keep_check_every)
        limits = dict(loss_tolerance=cfg.keep_loss_tolerance, loss_gain=cfg.keep_loss_gain, iou_drop=cfg.keep_iou_drop)
        rule = keep_rule(**ev, **limits)
        if (rule["fewer_artifacts"] or rule["clearly_better"]) and cfg.keep_iou_drop >= 0 \
                and hasattr(loss_fn, "silhouette_iou"):
            # the input view's silhouettes must hold (fit.losses.VertexLoss: against the reference masks)
            self.progress(self.total, self.best["loss"], "comparing silhouettes")
            ev["iou_skin"], ev["iou_s2"] = loss_fn.silhouette_iou(self.y_skin), loss_fn.silhouette_iou(self.best["Y"])
            rule = keep_rule(**ev, **limits)
        if not rule["improved"]:
            self.warnings.append(
                f"stage 2 does not beat pure skinning (loss {ev['loss_s2']:.6g} vs {ev['loss_skin']:.6g}, "
                f"blend-zone area distortion {ev['artifact_s2']:.4f} vs {ev['artifact_skin']:.4f}, "
                f"self-intersections {ev.get('crossings_s2', 0.0):.1f} vs {ev.get('crossings_skin', 0.0):.1f}"
                + ("" if rule["silhouette_held"] else f", silhouette IoU {ev['iou_s2']:.4f} vs {ev['iou_skin']:.4f}")
                + ")")
        return dict(ev, **rule)

    def report(self, kept: dict) -> dict:
        names = list(self.rig.names)
        logc_best, lab_best = self.best["logc"].cpu().numpy(), self.best["labels"]
        joint_of = np.zeros(len(logc_best), np.int64)  # joint of each best cluster
        for c in range(len(logc_best)):
            joint_of[c] = np.bincount(self.scene.tet_joint[lab_best == c]).argmax()
        ss, scene, dev, cfg = self.sim_stats, self.scene, self.dev, self.cfg
        steps = max(1, ss["steps"])
        return {
            "loss_skinning": self.loss_skin,
            "loss_initial": next((h for h in self.history if h is not None), None),
            "loss_final": self.best["loss"],
            "loss_per_iteration": self.history,
            "improved": kept["improved"],
            "better_fit": kept["better_fit"],
            "artifact_skinning": kept["artifact_skin"],
            "artifact_stage2": kept["artifact_s2"],
            "self_intersections_skinning": kept.get("crossings_skin", 0.0),
            "self_intersections_stage2": kept.get("crossings_s2", 0.0),
            "silhouette_iou_skinning": kept.get("iou_skin"),
            "silhouette_iou_stage2": kept.get("iou_s2"),
            "worse_than_skinning": not kept["improved"],
            "youngs_per_cluster": np.exp(logc_best).tolist(),
            "cluster_joint": [names[j] for j in joint_of],
            "cluster_tets": np.bincount(lab_best, minlength=len(logc_best)).tolist(),
            "levels_run": self.level + 1,
            "iterations": self.it_global - self.it_search,
            "plateau_stops": self.plateau_stops,  # per level that stopped early: its Adam iterations
            "gradient_stops": self.gradient_stops,  # per level stopped for a tiny gradient: its Adam iterations
            "first_order_gain_per_iteration": self.first_order_gain,  # lr |grad|_1 of each accepted Adam iteration
            "level_starts": self.level_starts,  # index in loss_per_iteration of each level's first Adam iteration
            "search_evaluations": self.search["evaluations"],
            "search_youngs": self.search["youngs"],
            "search_loss": self.search["loss"],
            "silhouette_hold": self.hold,
            "crossing_guard": self.guard,  # new crossings and, with the holds, input-view outline and colour changes
            "rejected_steps": self.rejected,
            "lr_final": self.lr,
            "n_tets": int(scene.system.n_tets),
            "n_tet_verts": int(scene.system.n_verts),
            "n_boundary": int(len(scene.b_idx)),
            "sim_scale": float(scene.scale),
            "newton_iters": int(ss["newton_iters"]),
            "newton_per_step": ss["newton_iters"] / steps,
            "forward_simulations": int(ss["forward_simulations"]),  # search, Adam and final evaluations
            "adjoint_solves": int(ss["adjoint_solves"]),  # backward passes (one per Adam iteration)
            "cg_iters": int(ss["cg_iters"]),  # forward PCG iterations, all Newton steps
            "cg_per_newton": ss["cg_iters"] / max(1, ss["newton_iters"]),
            "adjoint_cg_per_step": ss["adjoint_cg_iters"] / max(1, ss["adjoint_steps"]),
            "max_residual": ss["max_residual"],
            "unconverged_steps": int(ss["unconverged_steps"]),
            "adjoint_cg_iters": int(ss["adjoint_cg_iters"]),
            "adjoint_projected_steps": int(ss["adjoint_projected_steps"]),
            "cg_cuda_graph": (None if dev.type != "cuda" or not cfg.cg_cuda_graph
                              else scene.system._pcg_cache.get("graph_failed", "on")),
            "seconds_setup": self.t_setup,
            "seconds_sim": ss["sim_seconds"],
            "seconds": time.perf_counter() - self.t_start,
            "device": str(dev),
            "warnings": self.warnings,
        }


def refine(mesh, rig, motion, loss_fn, cfg, ctx=None, device="cpu", tet_mesh=None):
    """(records.VertexMotion of the refined surface, report dict); see the module docstring.

    ``tet_mesh`` optionally gives (tet_verts, tets) instead of tetrahedralising ``mesh``.
    """
    run = _Refinement(mesh, rig, motion, loss_fn, cfg, ctx, device, tet_mesh)
    run.search_common_stiffness()
    run.fit_levels()
    run.evaluate_final()
    y_ref = run.y_skin.double().cpu().numpy()  # what the guards compare with
    run.hold_silhouette(y_ref)
    run.revert_faults(y_ref)
    kept = run.keep(y_ref)
    vm = VertexMotion(motion.fps, run.best["Y"].cpu().numpy(), name=f"{getattr(motion, 'name', 'AnimaMimic')}Physics")
    return vm, run.report(kept)
