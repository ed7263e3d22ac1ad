"""Fixed-corotated tetrahedral FEM element terms as Warp kernels (float64, CPU or CUDA).

Energy density (Stomakhin et al. 2012), with signed singular values ``s`` of the
deformation gradient ``F = Ds Dm^-1`` (Warp's ``svd3`` returns rotations U, V and puts
the sign of det F on the smallest singular value):

    Psi(F) = mu * sum_i (s_i - 1)^2 + lam / 2 * (J - 1)^2,   J = s1 s2 s3 = det F
    P(F)   = 2 mu (F - R) + lam (J - 1) cof(F),             R = U V^T

The 9x9 Hessian dP/dF uses the analytic eigensystem of isotropic energies (Sifakis &
Teran; Smith et al. 2019 "Analytic eigensystems for isotropic distortion energies"):
three scaling modes ``U diag(q_k) V^T`` from the eigenvectors q_k of the 3x3 matrix
d2Psi/ds2, and for each pair (i, j) (k the third index) a twist mode
``U (e_i e_j^T - e_j e_i^T) V^T / sqrt 2`` with eigenvalue
``2 mu (1 - 2 / (s_i + s_j)) + lam (J - 1) s_k`` and a flip mode
``U (e_i e_j^T + e_j e_i^T) V^T / sqrt 2`` with eigenvalue ``2 mu - lam (J - 1) s_k``.
The projected (SPD) Hessian clamps negative eigenvalues to zero (mode HESS_PROJECTED) or
flips their sign (HESS_ABS, "absolute eigenvalue filtering", Chen et al. 2024, which keeps
rotational stiffness of compressed tets and converges much faster in Newton);
HESS_EXACT keeps them (used by the adjoint, where the true Hessian is required).
The element Hessian is ``vol * B^T (dP/dF) B`` with B = dvec(F)/dx, assembled per
mode as rank-one 12-vector products, giving 16 3x3 blocks per tet.

Lame parameters from per-tet Young's modulus E and Poisson ratio nu:
``mu = E / (2 (1 + nu))``, ``lam = E nu / ((1 + nu)(1 - 2 nu))``; every term is linear in E.
"""
from __future__ import annotations

import os

import numpy as np
import torch
import warp as wp

HESS_NONE, HESS_PROJECTED, HESS_EXACT, HESS_ABS = 0, 1, 2, 3

_INIT = False


def init_warp() -> None:
    """Initialise Warp once, quietly, with the kernel cache from ANIMAMIMIC_WARP_CACHE if set."""
    global _INIT
    if _INIT:
        return
    wp.config.quiet = True
    cache = os.environ.get("ANIMAMIMIC_WARP_CACHE")
    if cache:
        os.makedirs(cache, exist_ok=True)
        wp.config.kernel_cache_dir = cache
    wp.init()
    _INIT = True


def warp_device(device) -> str:
    """Warp device name for a torch device / string ('cpu', 'cuda', 'cuda:1')."""
    d = torch.device(device)
    if d.type == "cuda":
        return f"cuda:{d.index or 0}"
    return "cpu"


_f64 = wp.float64


@wp.func
def _mode(hess: wp.array2d(dtype=wp.mat33d), e: int, lam_m: wp.float64, Q: wp.mat33d,
          dm_inv_t: wp.mat33d, vol: wp.float64):
    """Add vol * lam_m * w w^T (w = B^T vec(Q), 12-vector as 4 vec3) into the 16 blocks of tet e."""
    W = Q * dm_inv_t
    w1 = wp.vec3d(W[0, 0], W[1, 0], W[2, 0])
    w2 = wp.vec3d(W[0, 1], W[1, 1], W[2, 1])
    w3 = wp.vec3d(W[0, 2], W[1, 2], W[2, 2])
    w0 = -(w1 + w2 + w3)
    c = vol * lam_m
    for a in range(4):
        wa = w0
        if a == 1:
            wa = w1
        elif a == 2:
            wa = w2
        elif a == 3:
            wa = w3
        for b in range(4):
            wb = w0
            if b == 1:
                wb = w1
            elif b == 2:
                wb = w2
            elif b == 3:
                wb = w3
            hess[e, a * 4 + b] = hess[e, a * 4 + b] + c * wp.outer(wa, wb)


@wp.kernel
def element_kernel(x: wp.array(dtype=wp.vec3d), tets: wp.array2d(dtype=wp.int32),
                   dm_inv: wp.array(dtype=wp.mat33d), vol: wp.array(dtype=wp.float64),
                   youngs: wp.array(dtype=wp.float64), nu: wp.float64, hess_mode: int,
                   energy: wp.array(dtype=wp.float64), grad: wp.array2d(dtype=wp.vec3d),
                   hess: wp.array2d(dtype=wp.mat33d)):
    e = wp.tid()
    i0 = tets[e, 0]
    i1 = tets[e, 1]
    i2 = tets[e, 2]
    i3 = tets[e, 3]
    x0 = x[i0]
    Ds = wp.matrix_from_cols(x[i1] - x0, x[i2] - x0, x[i3] - x0)
    Dmi = dm_inv[e]
    F = Ds * Dmi
    U = wp.mat33d()
    s = wp.vec3d()
    V = wp.mat33d()
    wp.svd3(F, U, s, V)
    one = _f64(1.0)
    two = _f64(2.0)
    E = youngs[e]
    mu = E / (two * (one + nu))
    lam = E * nu / ((one + nu) * (one - two * nu))
    J = s[0] * s[1] * s[2]
    v = vol[e]
    d0 = s[0] - one
    d1 = s[1] - one
    d2 = s[2] - one
    energy[e] = v * (mu * (d0 * d0 + d1 * d1 + d2 * d2) + _f64(0.5) * lam * (J - one) * (J - one))
    R = U * wp.transpose(V)
    f0 = wp.vec3d(F[0, 0], F[1, 0], F[2, 0])
    f1 = wp.vec3d(F[0, 1], F[1, 1], F[2, 1])
    f2 = wp.vec3d(F[0, 2], F[1, 2], F[2, 2])
    cof = wp.matrix_from_cols(wp.cross(f1, f2), wp.cross(f2, f0), wp.cross(f0, f1))
    P = two * mu * (F - R) + lam * (J - one) * cof
    dmt = wp.transpose(Dmi)
    G = v * (P * dmt)
    g1 = wp.vec3d(G[0, 0], G[1, 0], G[2, 0])
    g2 = wp.vec3d(G[0, 1], G[1, 1], G[2, 1])
    g3 = wp.vec3d(G[0, 2], G[1, 2], G[2, 2])
    grad[e, 0] = -(g1 + g2 + g3)
    grad[e, 1] = g1
    grad[e, 2] = g2
    grad[e, 3] = g3
    if hess_mode == 0:
        return
    for k in range(16):
        hess[e, k] = wp.mat33d()
    # scaling modes: eigen-decomposition of d2Psi/ds2
    p01 = s[0] * s[1]
    p02 = s[0] * s[2]
    p12 = s[1] * s[2]
    tj = two * J - one
    A = wp.mat33d(two * mu + lam * p12 * p12, lam * s[2] * tj, lam * s[1] * tj,
                  lam * s[2] * tj, two * mu + lam * p02 * p02, lam * s[0] * tj,
                  lam * s[1] * tj, lam * s[0] * tj, two * mu + lam * p01 * p01)
    Qa = wp.mat33d()
    da = wp.vec3d()
    wp.eig3(A, Qa, da)
    zero = _f64(0.0)
    for k in range(3):
        lk = da[k]
        if hess_mode == 1:
            lk = wp.max(lk, zero)
        elif hess_mode == 3:
            lk = wp.abs(lk)
        D = wp.mat33d(Qa[0, k], zero, zero, zero, Qa[1, k], zero, zero, zero, Qa[2, k])
        _mode(hess, e, lk, U * D * wp.transpose(V), dmt, v)
    # twist and flip modes for the pairs (0,1), (0,2), (1,2)
    r2 = _f64(0.7071067811865476)
    for pr in range(3):
        i = 0
        j = 1
        kk = 2
        if pr == 1:
            j = 2
            kk = 1
        elif pr == 2:
            i = 1
            j = 2
            kk = 0
        ssum = wp.max(s[i] + s[j], _f64(1.0e-6))
        lt = two * mu * (one - two / ssum) + lam * (J - one) * s[kk]
        lf = two * mu - lam * (J - one) * s[kk]
        if hess_mode == 1:
            lt = wp.max(lt, zero)
            lf = wp.max(lf, zero)
        elif hess_mode == 3:
            lt = wp.abs(lt)
            lf = wp.abs(lf)
        Tm = wp.mat33d()
        Tm[i, j] = r2
        Tm[j, i] = -r2
        Fm = wp.mat33d()
        Fm[i, j] = r2
        Fm[j, i] = r2
        _mode(hess, e, lt, U * Tm * wp.transpose(V), dmt, v)
        _mode(hess, e, lf, U * Fm * wp.transpose(V), dmt, v)


class Elements:
    """Static per-tet data (rest shape inverse, volume) and buffers for one tet mesh on a device."""

    def __init__(self, rest: np.ndarray, tets: np.ndarray, nu: float, device="cpu"):
        init_warp()
        self.torch_device = torch.device(device)
        self.device = warp_device(device)
        rest = np.asarray(rest, np.float64)
        tets = np.asarray(tets, np.int64)
        Dm = rest_matrices(rest, tets)
        self.volume_np = np.linalg.det(Dm) / 6.0
        if not np.all(self.volume_np > 0):
            raise ValueError("tet mesh has non-positive rest volumes")
        self.n_tets, self.n_verts = int(tets.shape[0]), int(rest.shape[0])
        self.nu = float(nu)
        dev = self.torch_device
        self.tets = torch.as_tensor(tets, device=dev)
        self._tets32 = torch.as_tensor(tets.astype(np.int32), device=dev).contiguous()
        self.dm_inv = torch.as_tensor(np.linalg.inv(Dm), device=dev).contiguous()
        self.volume = torch.as_tensor(self.volume_np, device=dev).contiguous()
        self._w_tets = wp.from_torch(self._tets32, dtype=wp.int32)
        self._w_dm = wp.from_torch(self.dm_inv, dtype=wp.mat33d)
        self._w_vol = wp.from_torch(self.volume, dtype=wp.float64)
        M = self.n_tets
        self.energy = torch.zeros(M, dtype=torch.float64, device=dev)
        self.grad = torch.zeros(M, 4, 3, dtype=torch.float64, device=dev)
        self.hess = torch.zeros(M, 16, 3, 3, dtype=torch.float64, device=dev)
        self._w_energy = wp.from_torch(self.energy, dtype=wp.float64)
        self._w_grad = wp.from_torch(self.grad, dtype=wp.vec3d)
        self._w_hess = wp.from_torch(self.hess, dtype=wp.mat33d)

    def evaluate(self, x: torch.Tensor, youngs: torch.Tensor, hess_mode: int = HESS_NONE):
        """Per-tet energy (M,), gradient (M, 4, 3) and, unless HESS_NONE, Hessian blocks (M, 16, 3, 3).

        The returned tensors are internal buffers, overwritten by the next call: clone to keep.
        """
        x = x.detach().to(self.torch_device, torch.float64).contiguous()
        E = youngs.detach().to(self.torch_device, torch.float64).contiguous()
        wx = wp.from_torch(x, dtype=wp.vec3d)
        wE = wp.from_torch(E, dtype=wp.float64)
        with _torch_stream(self.torch_device):
            wp.launch(element_kernel, dim=self.n_tets, device=self.device,
                      inputs=[wx, self._w_tets, self._w_dm, self._w_vol, wE, wp.float64(self.nu), int(hess_mode)],
                      outputs=[self._w_energy, self._w_grad, self._w_hess])
        return self.energy, self.grad, (self.hess if hess_mode != HESS_NONE else None)

    def scatter_grad(self, grad_e: torch.Tensor) -> torch.Tensor:
        """(M, 4, 3) per-tet nodal gradients -> (N, 3) vertex gradient."""
        out = torch.zeros(self.n_verts, 3, dtype=grad_e.dtype, device=grad_e.device)
        out.index_add_(0, self.tets.reshape(-1), grad_e.reshape(-1, 3))
        return out

    def lumped_mass(self, density: float) -> torch.Tensor:
        """(N,) lumped vertex masses: each tet gives density * volume / 4 to each corner."""
        m = torch.zeros(self.n_verts, dtype=torch.float64, device=self.torch_device)
        m.index_add_(0, self.tets.reshape(-1), (density * self.volume / 4.0).repeat_interleave(4))
        return m


class _torch_stream:
    """Run Warp launches on torch's current CUDA stream (no-op on CPU)."""

    def __init__(self, device: torch.device):
        self.device = device
        self._ctx = None

    def __enter__(self):
        if self.device.type == "cuda":
            self._ctx = wp.ScopedStream(wp.stream_from_torch(torch.cuda.current_stream(self.device)))
            self._ctx.__enter__()
        return self

    def __exit__(self, *exc):
        if self._ctx is not None:
            self._ctx.__exit__(*exc)
        return False


def rest_matrices(rest: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(M, 3, 3) rest edge matrices Dm = [x1 - x0, x2 - x0, x3 - x0] (columns)."""
    p = rest[tets]
    return np.stack([p[:, 1] - p[:, 0], p[:, 2] - p[:, 0], p[:, 3] - p[:, 0]], axis=-1)


def lame(youngs, nu):
    """(mu, lam) Lame parameters from Young's modulus and Poisson ratio."""
    return youngs / (2 * (1 + nu)), youngs * nu / ((1 + nu) * (1 - 2 * nu))
