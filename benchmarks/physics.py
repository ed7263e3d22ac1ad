"""Stage-2 FEM benchmark: seconds per Newton iteration and per simulated frame against tet count.

A soft bar (regular tet grid, Kuhn split) with its bottom layer fixed and its top layer
bent and shifted by a prescribed motion is simulated by backward Euler (Newton + block-
Jacobi PCG, physics/solver.py), then the adjoint pass (physics/adjoint.py) is timed on a
loss of the final positions.  Per size it also times the element kernel (energy +
gradient, + projected Hessian), the CSR assembly and one PCG iteration.

    python benchmarks/physics.py --device cpu --out physics_cpu.json
    python benchmarks/physics.py --device cuda --sizes 1000,10000,50000,200000 --out physics_cuda.json
    python benchmarks/physics.py --sizes "" --asset ../shared/assets/khronos_CesiumMan.glb --out artifacts.json

``--asset`` adds a skinning-artifact comparison on a glTF clip (ground-truth motion, default
E, no fitting): blend-zone triangle-area distortion and self-intersections, LBS vs stage 2.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from animamimic_addon.bench.report import emit, machine, sync  # noqa: E402
from animamimic_addon.physics import adjoint, fem  # noqa: E402
from animamimic_addon.physics import solver as S
from animamimic_addon.physics import tets as tetmod

SHAPES = {1000: (4, 4, 10), 10000: (8, 8, 26), 50000: (14, 14, 43), 200000: (22, 22, 69)}


def shape_for(n: int):
    if n in SHAPES:
        return SHAPES[n]
    k = max(1, round((n / 6 / 3) ** (1 / 3)))
    return (k, k, max(1, round(n / 6 / k / k)))


def timeit(fn, device, reps=5):
    fn()
    sync(device)
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    sync(device)
    return (time.perf_counter() - t0) / reps


def bench_size(n_target: int, device: str, frames: int, youngs: float, adjoint_pass: bool,
               cg_graph: bool = True) -> dict:
    shape = shape_for(n_target)
    nx, ny, nz = shape
    v, t = tetmod.box_tets(shape, (0, 0, 0), (0.1, 0.1 * ny / nx, 0.1 * nz / nx))
    L = v[:, 2].max()
    bottom = np.nonzero(v[:, 2] < 1e-9)[0]
    top = np.nonzero(v[:, 2] > L - 1e-9)[0]
    b = np.concatenate([bottom, top])
    t0 = time.perf_counter()
    sysm = S.System(v, t, b, 1000.0, 0.4, device)
    setup = time.perf_counter() - t0
    E = torch.full((len(t),), youngs, dtype=torch.float64, device=sysm.device)
    B, G = [], []
    w = (v[:, 2] / L)[:, None]  # skinning-like guess: blend of the fixed bottom and the moving top
    for f in range(frames):
        a = 0.5 * np.sin(np.pi * f / max(1, frames - 1))
        R = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
        c = np.array([0.05, 0.05, L])
        moved = (v - c) @ R.T + c + np.array([0.02 * a, 0, 0])
        B.append(np.concatenate([v[bottom], moved[top]]))
        G.append((1 - w) * v + w * moved)
    B, G = np.array(B), np.array(G)
    x0 = torch.tensor(v, device=sysm.device)
    v0 = torch.zeros_like(x0)
    # element kernel, assembly and PCG iteration timings (after warm-up)
    t_el = timeit(lambda: sysm.el.evaluate(x0, E, fem.HESS_NONE), device)
    t_el_h = timeit(lambda: sysm.el.evaluate(x0, E, fem.HESS_PROJECTED), device)
    xp = x0 + 0.01 * torch.randn_like(x0)
    He = sysm.el.evaluate(xp, E, fem.HESS_PROJECTED)[2].clone()
    t_asm = timeit(lambda: sysm.matrix(He, 1 / 24), device)
    A, Dinv = sysm.matrix(He, 1 / 24)
    rhs = torch.randn(sysm.n_free, 3, dtype=torch.float64, device=sysm.device)
    t_cg = timeit(lambda: S.pcg(A, Dinv, rhs, 0.0, 32, cg_graph), device, reps=3) / 32
    opt = S.SolverOptions(cg_graph=cg_graph)
    st: dict = {}
    logE = torch.log(E).clone().requires_grad_(adjoint_pass)
    sync(device)
    t0 = time.perf_counter()
    X = adjoint.rollout(sysm, logE, x0, v0, B, opt, 1 / 24, 1, G, st)
    sync(device)
    t_fwd = time.perf_counter() - t0
    graph_error = A.cache.get("graph_failed")
    out = {"tets": int(len(t)), "verts": int(len(v)), "cg_graph": cg_graph and device.startswith("cuda"),
           "cg_graph_error": graph_error, "dofs_free": 3 * sysm.n_free, "grid": list(shape),
           "setup_s": setup, "element_energy_grad_s": t_el, "element_with_hessian_s": t_el_h,
           "assembly_s": t_asm, "pcg_iteration_s": t_cg, "frames": frames - 1,
           "newton_iters": st["newton_iters"], "newton_per_frame": st["newton_iters"] / (frames - 1),
           "cg_iters": st["cg_iters"], "max_residual": st["max_residual"],
           "unconverged_steps": st["unconverged_steps"],
           "seconds_forward": t_fwd, "seconds_per_frame": t_fwd / (frames - 1),
           "seconds_per_newton_iter": t_fwd / max(1, st["newton_iters"])}
    if adjoint_pass:
        t0 = time.perf_counter()
        (X[-1] ** 2).sum().backward()
        sync(device)
        t_bwd = time.perf_counter() - t0
        out.update({"seconds_adjoint": t_bwd, "seconds_adjoint_per_frame": t_bwd / (frames - 1),
                    "adjoint_cg_iters": st.get("adjoint_cg_iters", 0),
                    "grad_finite": bool(torch.isfinite(logE.grad).all())})
    return out


def bench_artifacts(path: str, device: str, n_frames: int, fps: float, edge_length_fac: float) -> dict:
    """Skinning artifacts (blend-zone area distortion, self-intersections) of LBS vs the stage-2
    simulation at the default Young's modulus (no fitting) on a glTF clip's ground-truth motion."""
    from animamimic_addon import kinematics as kin
    from animamimic_addon.io.gltf import load_asset, sample_clip
    from animamimic_addon.physics import metrics, stage2
    from animamimic_addon.physics.config import Stage2Config

    asset = load_asset(path)
    names = [c.name for c in asset.clips]
    pick = [n for n in names if any(k in n.lower() for k in ("walk", "run", "gallop"))]
    motion = sample_clip(asset, pick[0] if pick else 0, fps, n_frames)
    mesh, rig = asset.mesh, asset.rig
    y_skin = kin.motion_vertices(rig, motion, mesh.vertices)
    ys = torch.as_tensor(y_skin, device=device)
    cfg = Stage2Config(edge_length_fac=edge_length_fac, fit_iterations=0, levels=1)
    t0 = time.perf_counter()
    vm, rep = stage2.refine(mesh, rig, motion, lambda v, f: ((v - ys[f]) ** 2).sum(-1).mean(), cfg, device=device)
    secs = time.perf_counter() - t0
    mask = metrics.blend_faces(rig, mesh.faces)
    out = {"asset": Path(path).name, "clip": pick[0] if pick else names[0] if names else 0, "frames": n_frames,
           "fps": fps, "verts": mesh.n_vertices, "blend_faces": int(mask.sum()), "n_tets": rep["n_tets"],
           "seconds_refine": secs, "seconds_setup": rep["seconds_setup"], "newton_per_step": rep["newton_per_step"],
           "unconverged_steps": rep["unconverged_steps"],
           "area_distortion_blend_skin": metrics.area_distortion(y_skin, mesh.vertices, mesh.faces, mask),
           "area_distortion_blend_physics": metrics.area_distortion(vm.positions, mesh.vertices, mesh.faces, mask),
           "area_distortion_all_skin": metrics.area_distortion(y_skin, mesh.vertices, mesh.faces),
           "area_distortion_all_physics": metrics.area_distortion(vm.positions, mesh.vertices, mesh.faces),
           "self_intersections_skin": int(sum(metrics.self_intersections_per_frame(y_skin, mesh.faces))),
           "self_intersections_physics": int(sum(metrics.self_intersections_per_frame(vm.positions, mesh.faces))),
           "max_deviation_from_skin_rel": float(np.abs(vm.positions - y_skin).max() / mesh.diagonal())}
    return out


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--sizes", default="1000,10000,50000", help="target tet counts, comma separated")
    ap.add_argument("--frames", type=int, default=6, help="frames per rollout (first is the initial state)")
    ap.add_argument("--youngs", type=float, default=2e4)
    ap.add_argument("--no-adjoint", action="store_true")
    ap.add_argument("--asset", action="append", default=[], help="glTF clip(s) for the skinning-artifact comparison")
    ap.add_argument("--asset-frames", type=int, default=6)
    ap.add_argument("--asset-fps", type=float, default=12.0)
    ap.add_argument("--edge-length-fac", type=float, default=0.08)
    ap.add_argument("--cg-modes", default="graph",
                    help="PCG on CUDA, comma separated: graph (CUDA-graph blocks) and/or sync "
                         "(host check per iteration)")
    ap.add_argument("--out", default="")
    a = ap.parse_args(argv)
    if a.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda asked for, but torch sees no CUDA device")
    fem.init_warp()
    res = {"benchmark": "physics", "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": machine(a.device, warp=__import__("warp").__version__), "config": vars(a), "results": []}
    for n in [int(s) for s in a.sizes.split(",") if s.strip()]:
        for mode in [m.strip() for m in a.cg_modes.split(",") if m.strip()]:
            r = bench_size(n, a.device, a.frames, a.youngs, not a.no_adjoint, mode == "graph")
            res["results"].append(r)
            print(f"# {r['tets']} tets, PCG {mode}: {r['seconds_per_frame']:.3f} s/frame, "
                  f"{r['seconds_per_newton_iter']:.4f} s/newton, {r['pcg_iteration_s'] * 1e3:.3f} ms/PCG iteration, "
                  f"{r['cg_iters']} PCG iterations{' (' + r['cg_graph_error'] + ')' if r['cg_graph_error'] else ''}",
                  file=sys.stderr, flush=True)
    res["artifacts"] = []
    for path in a.asset:
        r = bench_artifacts(path, a.device, a.asset_frames, a.asset_fps, a.edge_length_fac)
        res["artifacts"].append(r)
        print(f"# {r['asset']}: area distortion {r['area_distortion_blend_skin']:.4f} -> "
              f"{r['area_distortion_blend_physics']:.4f}, self-intersections {r['self_intersections_skin']} -> "
              f"{r['self_intersections_physics']}", file=sys.stderr, flush=True)
    return emit(res, a.out)


if __name__ == "__main__":
    main()
