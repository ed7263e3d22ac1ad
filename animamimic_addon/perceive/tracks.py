"""2D tracks of surface points through the reference frames.

Query points: the rest mesh is rasterised with the reference camera; visible pixels inside
the frame-0 mask (eroded so that no point sits on the silhouette edge) are spread over the
object on a grid with one point per cell, choosing the cell pixel with the strongest
Shi-Tomasi corner response (good features to track) when the frame has texture.  Each point
keeps its (face, barycentric) surface coordinates; its frame-0 position is the exact
projection of that surface point.

Default trackers (OpenCV, no weights), selected by ``cfg.tracks``:

* ``"flow"`` (default): chained DIS dense optical flow, forward-backward consistency of the flows.
* ``"lk"``: pyramidal Lucas-Kanade frame to frame with a forward-backward check.

(benchmarks/perceive.py: equal median error, flow keeps ~99 % of the visible points, LK ~95 %.)

Both then (``cfg.track_anchor``) refine every chained position by Lucas-Kanade directly from
frame 0 (initialised at the chained position), kept when its own forward-backward error is
small and it stays close to the chained estimate: this removes the random-walk drift of
chaining while appearance still resembles frame 0.

Visibility / confidence per frame: a point is *visible* when the tracker succeeded, its
forward-backward error is below ``cfg.track_fb_px`` and it lies inside the frame's mask
(dilated by ``cfg.track_mask_margin_px``); its confidence is ``exp(-0.5 (fb / track_fb_px)^2)``
(so in (0.6, 1] when visible) and 0 when not.  **Lost points**: once a point fails it stops
being chained.  With ``cfg.track_reacquire`` it is searched for again in every later frame:
its position is predicted by the affine motion (frame 0 -> t) of its 8 nearest visible
neighbours, refined by Lucas-Kanade from its frame-0 appearance and accepted under the same
forward-backward, mask and distance checks; otherwise (and without re-acquisition) it stays
lost.  Only points valid in frame 0 can be re-acquired.  A lost point's position is the neighbour prediction
(always finite), with visibility 0, so consumers must weight by ``track_vis``.

Coordinates follow :mod:`animamimic_addon.records`: (x, y) with pixel centres at
integer + 0.5 (OpenCV's calls use integer centres; the conversion is done here).

Plug-ins with local weights (never downloaded): :class:`CoTracker3Tracker` (CC-BY-NC-4.0),
:class:`AllTrackerTracker`.
"""
from __future__ import annotations

import importlib.util
import inspect
import os
import sys
from pathlib import Path

import cv2
import numpy as np

from ..device import torch_device
from ..errors import InputError, MissingWeights
from .masks import LocalWeightsPlugin, dis_flow, resolve_weights, to_gray_u8


# -- query points --------------------------------------------------------------------------------
def sample_query_pixels(valid: np.ndarray, n: int, image: np.ndarray | None = None, seed: int = 0,
                        erode_px: int = 4, edge_px: float = 8.0) -> np.ndarray:
    """(M, 2) int pixel (row, col) spread over ``valid``: one per grid cell, best corner in the cell.

    Points keep ``erode_px`` from the region's border and the corner score is damped within
    ``edge_px`` of it, where a tracking window would straddle the (differently moving)
    background; both margins shrink with the part's own half-width (:func:`part_half_width`),
    so thin parts (legs, tails at a low resolution) keep their points along their middle.
    """
    d = cv2.distanceTransform(valid.astype(np.uint8), cv2.DIST_L2, 3)
    half = part_half_width(d, 2 * int(erode_px) + 1)
    for r in range(max(0, int(erode_px)), -1, -1):  # as much inset as the region affords
        v = d > np.minimum(r, 0.5 * half)  # (d is 0 outside the region)
        if v.sum() >= max(2 * n, 1):
            break
    ys, xs = np.nonzero(v)
    if len(ys) == 0 or n <= 0:
        return np.zeros((0, 2), np.int64)
    rng = np.random.default_rng(seed)
    if image is not None:
        score = cv2.cornerMinEigenVal(to_gray_u8(image), 5).astype(np.float64)
        score = score / (score.max() + 1e-12)
        if edge_px > 0:
            score = score * np.clip(d / np.clip(half, 1.0, edge_px), 0.05, 1.0)
    else:
        score = np.zeros(v.shape)
    # Cell size so that about n cells are covered; shrink until enough cells are occupied.
    cell = max(1.0, np.sqrt(len(ys) / n))
    for _ in range(12):
        off = rng.uniform(0, cell, 2)
        cy = np.floor((ys + off[0]) / cell).astype(np.int64)
        cx = np.floor((xs + off[1]) / cell).astype(np.int64)
        key = cy * (int(v.shape[1] / cell) + 3) + cx
        if len(np.unique(key)) >= n or cell <= 1.0:
            break
        cell = max(1.0, cell * 0.9)
    # In each cell: the best feature score, ties broken by a random jitter.
    s = score[ys, xs] + 1e-3 * rng.random(len(ys))
    order = np.lexsort((-s, key))
    first = np.ones(len(order), bool)
    first[1:] = key[order][1:] != key[order][:-1]
    pick = order[first]
    if len(pick) > n:  # keep the best-scoring cells, spread (random among equals)
        pick = (pick[np.argsort(-s[pick], kind="stable")[:n]] if image is not None
                else rng.choice(pick, n, replace=False))
    return np.stack([ys[pick], xs[pick]], 1).astype(np.int64)


def part_half_width(dist: np.ndarray, window: int) -> np.ndarray:
    """(H, W) local half-width of a region: the largest distance to its border within ``window`` px (``dist`` from
    cv2.distanceTransform)."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (window, window))
    return cv2.dilate(dist, k)


def surface_points(vertices: np.ndarray, faces: np.ndarray, face: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N, 3) points at barycentric coordinates ``bary`` of faces ``face``."""
    tri = vertices[faces[face]]  # N, 3, 3
    return np.einsum("nk,nkc->nc", bary.astype(np.float64), tri.astype(np.float64))


def queries_from_fragments(face_id: np.ndarray, bary: np.ndarray, mask: np.ndarray | None, n: int,
                           image: np.ndarray | None = None, seed: int = 0):
    """(face (N,), bary (N, 3)) of query points from rasterised face-id / barycentric maps."""
    valid = face_id >= 0
    if mask is not None:
        vm = valid & (mask > 0.5)
        if vm.sum() >= max(16, n // 4):
            valid = vm
    px = sample_query_pixels(valid, n, image, seed)
    return face_id[px[:, 0], px[:, 1]].astype(np.int64), bary[px[:, 0], px[:, 1]].astype(np.float32)


# -- helpers ---------------------------------------------------------------------------------
def _inside_mask(pts: np.ndarray, mask_dil: np.ndarray | None) -> np.ndarray:
    H, W = (mask_dil.shape if mask_dil is not None else (None, None))
    if mask_dil is None:
        return np.ones(len(pts), bool)
    xi = np.floor(pts[:, 0]).astype(np.int64)
    yi = np.floor(pts[:, 1]).astype(np.int64)
    ok = (xi >= 0) & (yi >= 0) & (xi < W) & (yi < H)
    out = np.zeros(len(pts), bool)
    out[ok] = mask_dil[yi[ok], xi[ok]]
    return out


def _in_image(pts: np.ndarray, H: int, W: int) -> np.ndarray:
    return (pts[:, 0] >= 0) & (pts[:, 1] >= 0) & (pts[:, 0] <= W) & (pts[:, 1] <= H) & np.isfinite(pts).all(1)


def fit_affine_2d(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """(2, 3) least-squares affine map src -> dst (translation only when fewer than 3 pairs)."""
    if len(src) < 3:
        A = np.zeros((2, 3))
        A[:, :2] = np.eye(2)
        A[:, 2] = (dst - src).mean(0) if len(src) else 0.0
        return A
    X = np.concatenate([src, np.ones((len(src), 1))], 1)
    sol, *_ = np.linalg.lstsq(X, dst, rcond=None)
    return sol.T


def predict_from_neighbours(p0: np.ndarray, idx: np.ndarray, ref0: np.ndarray, ref_t: np.ndarray, k: int = 8):
    """Positions at t of points ``p0[idx]`` by the local affine motion of the k nearest reference points."""
    out = np.empty((len(idx), 2))
    if len(ref0) == 0:
        out[:] = p0[idx]
        return out
    kk = min(k, len(ref0))
    for i, j in enumerate(idx):
        d = np.sum((ref0 - p0[j]) ** 2, 1)
        nn = np.argpartition(d, kk - 1)[:kk] if kk < len(ref0) else np.arange(len(ref0))
        A = fit_affine_2d(ref0[nn], ref_t[nn])
        # Guard degenerate (collinear) fits: fall back to the median translation.
        if not np.all(np.isfinite(A)) or abs(np.linalg.det(A[:, :2])) < 1e-3 or abs(np.linalg.det(A[:, :2])) > 1e3:
            out[i] = p0[j] + np.median(ref_t[nn] - ref0[nn], 0)
        else:
            out[i] = A[:, :2] @ p0[j] + A[:, 2]
    return out


class _LK:
    """Pyramidal Lucas-Kanade calls in records pixel coordinates."""

    def __init__(self, window: int, levels: int):
        self.params = dict(winSize=(int(window), int(window)), maxLevel=int(levels),
                           criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))

    def __call__(self, a, b, pts, guess=None, levels=None):
        """Track ``pts`` from grey image a into b; returns (new pts, ok)."""
        if len(pts) == 0:
            return pts.copy(), np.zeros(0, bool)
        p = (pts - 0.5).astype(np.float32).reshape(-1, 1, 2)
        kw = dict(self.params)
        if levels is not None:
            kw["maxLevel"] = int(levels)
        if guess is not None:
            g = (guess - 0.5).astype(np.float32).reshape(-1, 1, 2)
            q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, g.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW, **kw)
        else:
            q, st, _ = cv2.calcOpticalFlowPyrLK(a, b, p, None, **kw)
        q = q.reshape(-1, 2).astype(np.float64) + 0.5
        ok = st.reshape(-1).astype(bool) & np.isfinite(q).all(1)
        return q, ok

    def fb(self, a, b, pts, guess=None, levels=None):
        """Forward a->b then back b->a: (new pts, fb error, ok)."""
        q, ok1 = self(a, b, pts, guess, levels)
        r, ok2 = self(b, a, q, pts, levels)
        err = np.linalg.norm(r - pts, axis=1)
        err[~(ok1 & ok2)] = np.inf
        return q, err, ok1 & ok2


def patches(img: np.ndarray, pts: np.ndarray, window: int) -> np.ndarray:
    """(N, window^2) bilinear grey patches of img centred on records-convention points."""
    r = (np.arange(int(window)) - (int(window) - 1) / 2.0).astype(np.float32)
    dx, dy = np.meshgrid(r, r)
    q = (np.asarray(pts).reshape(-1, 2) - 0.5).astype(np.float32)
    mx = (q[:, 0, None, None] + dx[None]).reshape(len(q), -1)
    my = (q[:, 1, None, None] + dy[None]).reshape(len(q), -1)
    return _remap_rows(img, mx, my)


def template_error(template: np.ndarray, img: np.ndarray, pts: np.ndarray, window: int) -> np.ndarray:
    """(N,) mean absolute grey difference between (N, window^2) template patches and img's patches at pts."""
    return np.abs(patches(img, pts, window) - template).mean(1)


def patch_error(a: np.ndarray, pa: np.ndarray, b: np.ndarray, pb: np.ndarray, window: int) -> np.ndarray:
    """(N,) mean absolute grey difference of the window x window patches of a at pa and b at pb (bilinear)."""
    if len(pa) == 0:
        return np.zeros(0)
    return template_error(patches(a, pa, window), b, pb, window)


def _remap_rows(img: np.ndarray, mx: np.ndarray, my: np.ndarray, rows: int = 16384) -> np.ndarray:
    """Bilinear samples of img at (mx, my) maps (N, K), in row chunks (cv2.remap needs < 32767 rows)."""
    out = [cv2.remap(img, mx[i:i + rows], my[i:i + rows], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
           for i in range(0, len(mx), rows)]
    return np.concatenate(out).reshape(mx.shape).astype(np.float32)


def _sample_flow(flow: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Bilinear flow (x, y) at records-convention points."""
    p = (pts - 0.5).astype(np.float32)
    fx = _remap_rows(np.ascontiguousarray(flow[..., 0]), p[:, 0:1], p[:, 1:2])
    fy = _remap_rows(np.ascontiguousarray(flow[..., 1]), p[:, 0:1], p[:, 1:2])
    return np.concatenate([fx.reshape(-1, 1), fy.reshape(-1, 1)], 1).astype(np.float64)


# -- classical tracker ---------------------------------------------------------------------------
def track_points(images: np.ndarray, pts0: np.ndarray, masks: np.ndarray | None, cfg, method: str = "lk",
                 ctx=None) -> tuple[np.ndarray, np.ndarray]:
    """(T, N, 2) tracks and (T, N) visibility/confidence of frame-0 points (see module doc)."""
    T, H, W = images.shape[:3]
    N = len(pts0)
    tracks = np.zeros((T, N, 2), np.float64)
    vis = np.zeros((T, N), np.float32)
    if N == 0:
        return tracks.astype(np.float32), vis
    thr = float(cfg.track_fb_px)
    lk = _LK(cfg.lk_window, cfg.lk_levels)
    gray = [to_gray_u8(im) for im in images]
    margin = int(cfg.track_mask_margin_px)
    kern = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1)) if margin > 0 else None

    def mask_dil(t):
        if masks is None:
            return None
        m = (masks[t] > 0.5).astype(np.uint8)
        return (cv2.dilate(m, kern) if kern is not None else m).astype(bool)

    md0 = mask_dil(0)
    tracks[0] = pts0
    alive = _in_image(pts0, H, W) & _inside_mask(pts0, md0)
    vis[0] = alive.astype(np.float32)
    dis = None
    if method == "flow":
        preset = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                  "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}.get(cfg.flow_preset)
        if preset is None:
            raise InputError("perceive.flow_preset", f"unknown DIS preset {cfg.flow_preset!r}")
        dis = preset
    elif method != "lk":
        raise InputError("perceive.tracks", f"unknown classical tracker {method!r}; use lk or flow")
    ever = alive.copy()  # points that were valid in frame 0 (only those can be re-acquired)
    for t in range(1, T):
        a, b = gray[t - 1], gray[t]
        md = mask_dil(t)
        cur = tracks[t - 1].copy()
        fb = np.full(N, np.inf)
        idx = np.nonzero(alive)[0]
        if len(idx):
            if dis is not None:
                f = dis_flow(a, b, cfg.flow_preset)
                g = dis_flow(b, a, cfg.flow_preset)
                q = tracks[t - 1, idx] + _sample_flow(f, tracks[t - 1, idx])
                r = q + _sample_flow(g, q)
                e = np.linalg.norm(r - tracks[t - 1, idx], axis=1)
                ok = np.isfinite(q).all(1)
            else:
                q, e, ok = lk.fb(a, b, tracks[t - 1, idx])
            if cfg.track_anchor and t > 1:
                qa, ea, oka = lk.fb(gray[0], b, pts0[idx], guess=q, levels=1)
                use = oka & (ea < thr) & (np.linalg.norm(qa - q, axis=1) < max(2.0, 2 * thr))
                if cfg.track_anchor_check and use.any():  # only where it matches frame 0's patch better
                    w = cfg.lk_window
                    u = np.nonzero(use)[0]
                    tpl = patches(gray[0], pts0[idx[u]], w)  # frame 0's template, sampled once for both
                    use[u[template_error(tpl, b, qa[u], w) >= template_error(tpl, b, q[u], w)]] = False
                q = np.where(use[:, None], qa, q)
                e = np.where(use, np.minimum(ea, e), e)
                ok = ok | use
            cur[idx] = np.where(ok[:, None], q, cur[idx])
            fb[idx] = np.where(ok, e, np.inf)
        good = alive & (fb < thr) & _in_image(cur, H, W) & _inside_mask(cur, md)
        lost = ~good
        # Predict lost points from their visible neighbours' motion since frame 0.
        lidx = np.nonzero(lost & ever)[0]
        gidx = np.nonzero(good)[0]
        if len(lidx):
            # Too few visible neighbours: keep the last (predicted) positions as the guess.
            pred = predict_from_neighbours(pts0, lidx, pts0[gidx], cur[gidx]) if len(gidx) >= 3 \
                else tracks[t - 1, lidx].copy()
            cur[lidx] = pred
            if cfg.track_reacquire:
                qa, ea, oka = lk.fb(gray[0], b, pts0[lidx], guess=pred)
                acc = oka & (ea < thr) & (np.linalg.norm(qa - pred, axis=1) < 0.5 * cfg.lk_window) \
                    & _in_image(qa, H, W) & _inside_mask(qa, md)
                cur[lidx[acc]] = qa[acc]
                fb[lidx[acc]] = ea[acc]
                good[lidx[acc]] = True
        nidx = np.nonzero(~ever)[0]  # never valid: follow the neighbours, invisible
        if len(nidx) and len(gidx) >= 3:
            cur[nidx] = predict_from_neighbours(pts0, nidx, pts0[gidx], cur[gidx])
        cur = np.where(np.isfinite(cur), cur, tracks[t - 1])
        tracks[t] = cur
        alive = good
        vis[t] = np.where(good, np.exp(-0.5 * (np.minimum(fb, 1e6) / max(thr, 1e-6)) ** 2), 0.0)
        if ctx is not None:
            ctx.progress("perceive", t, T - 1, message=f"tracks ({method})")
    return tracks.astype(np.float32), vis


class ClassicalTracker:
    """OpenCV Lucas-Kanade or DIS-flow tracker (no learned weights)."""

    def __init__(self, cfg, method: str):
        self.cfg, self.name = cfg, method

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "ClassicalTracker":
        return cls(cfg, cls.name)

    def available(self) -> tuple[bool, str]:
        return True, "built in (OpenCV)"

    def __call__(self, images, pts0, masks=None, ctx=None):
        return track_points(images, pts0, masks, self.cfg, self.name, ctx)


class FlowTracker(ClassicalTracker):
    """Chained DIS dense optical flow, forward-backward checked (OpenCV, no learned weights)."""

    name = "flow"


class LKTracker(ClassicalTracker):
    """Pyramidal Lucas-Kanade, forward-backward checked (OpenCV, no learned weights)."""

    name = "lk"


# -- learned plug-ins ----------------------------------------------------------------------------
class CoTracker3Tracker(LocalWeightsPlugin):
    """CoTracker3 offline model from a local ``scaled_offline.pth`` (code: a local co-tracker install)."""

    name = "cotracker3"
    licence = "CC-BY-NC-4.0 (CoTracker3 code and weights)"
    default_file = "scaled_offline.pth"

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "CoTracker3Tracker":
        return cls(cfg.cotracker_checkpoint, cfg.weights_dir, device)

    def available(self) -> tuple[bool, str]:
        if not self.checkpoint.is_file():
            return False, (f"CoTracker3 checkpoint not found at {self.checkpoint}; download "
                           f"{self.checkpoint.name} (huggingface.co/facebook/cotracker3) and put it there")
        if importlib.util.find_spec("cotracker") is None:
            return False, ("the 'cotracker' package is not installed (git clone facebookresearch/co-tracker "
                           "and pip install -e it)")
        return True, f"CoTracker3 from {self.checkpoint}"

    def _load(self):
        if self._model is not None:
            return self._model
        ok, why = self.available()
        if not self.checkpoint.is_file():
            raise MissingWeights("CoTracker3 track plug-in", why)
        if not ok:
            raise InputError("CoTracker3 track plug-in", why)
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        from cotracker.predictor import CoTrackerPredictor  # noqa: PLC0415 - optional plug-in

        # CoTracker3's predictor takes (checkpoint, offline, v2, window_len); CoTracker2's (checkpoint, window_len).
        params = inspect.signature(CoTrackerPredictor.__init__).parameters
        kw = {"checkpoint": str(self.checkpoint)}
        if "offline" in params:
            kw.update(offline=True, window_len=60)
        self._model = CoTrackerPredictor(**kw)
        self._model = self._model.to(torch_device(self.device)).eval()
        return self._model

    def __call__(self, images, pts0, masks=None, ctx=None):
        import torch  # noqa: PLC0415

        model = self._load()
        dev = torch_device(self.device)
        video = torch.from_numpy(np.ascontiguousarray(images.transpose(0, 3, 1, 2)) * 255.0)[None].float().to(dev)
        q = np.concatenate([np.zeros((len(pts0), 1)), pts0 - 0.5], 1)  # (t, x, y), integer pixel centres
        queries = torch.from_numpy(q).float()[None].to(dev)
        with torch.inference_mode():
            tr, vi = model(video, queries=queries)
        tracks = tr[0].float().cpu().numpy() + 0.5
        vis = vi[0].float().cpu().numpy().astype(np.float32)
        if masks is not None:
            vis = vis * _mask_membership(tracks, masks)
        return tracks.astype(np.float32), vis


class AllTrackerTracker:
    """AllTracker (dense point tracking) from a local clone and a local ``alltracker.pth``."""

    name = "alltracker"
    licence = "see github.com/aharley/alltracker (check before redistribution)"
    default_file = "alltracker.pth"

    def __init__(self, checkpoint: str = "", code: str = "", weights_dir: str = "", device: str = "cpu"):
        self.checkpoint = resolve_weights(checkpoint or self.default_file, weights_dir)
        self.code = Path(os.path.expanduser(code)) if code else None
        self.device = device
        self._model = None

    @classmethod
    def from_config(cls, cfg, device: str = "cpu") -> "AllTrackerTracker":
        return cls(cfg.alltracker_checkpoint, cfg.alltracker_code, cfg.weights_dir, device)

    def available(self) -> tuple[bool, str]:
        if not self.checkpoint.is_file():
            return False, (f"AllTracker checkpoint not found at {self.checkpoint}; download "
                           f"{self.checkpoint.name} (huggingface.co/aharley/alltracker) and put it there")
        if self.code is None or not (self.code / "nets" / "alltracker.py").is_file():
            return False, ("AllTracker code not found: set perceive.alltracker_code to a local clone of "
                           "github.com/aharley/alltracker (it has nets/alltracker.py)")
        return True, f"AllTracker from {self.checkpoint}"

    def _load(self):
        if self._model is not None:
            return self._model
        ok, why = self.available()
        if not self.checkpoint.is_file():
            raise MissingWeights("AllTracker track plug-in", why)
        if not ok:
            raise InputError("AllTracker track plug-in", why)
        import torch  # noqa: PLC0415

        if str(self.code) not in sys.path:
            sys.path.insert(0, str(self.code))
        from nets.alltracker import Net  # noqa: PLC0415 - optional plug-in from a local clone

        tiny = "tiny" in self.checkpoint.name
        model = Net(16, use_basicencoder=True, no_split=True) if tiny else Net(16)
        state = torch.load(str(self.checkpoint), map_location="cpu", weights_only=True)
        model.load_state_dict(state.get("model", state), strict=True)
        self._model = model.to(torch_device(self.device)).eval()
        return self._model

    def __call__(self, images, pts0, masks=None, ctx=None):
        import torch  # noqa: PLC0415

        model = self._load()
        dev = torch_device(self.device)
        T, H, W = images.shape[:3]
        H8, W8 = -(-H // 8) * 8, -(-W // 8) * 8
        pad = np.pad(images, ((0, 0), (0, H8 - H), (0, W8 - W), (0, 0)), mode="edge")
        rgbs = torch.from_numpy(np.ascontiguousarray(pad.transpose(0, 3, 1, 2)) * 255.0)[None].float().to(dev)
        with torch.inference_mode():
            flows, visconf, _, _ = model.forward_sliding(rgbs, iters=4, sw=None, is_training=False)
        flows = flows[0].float().cpu().numpy()  # T, 2, H8, W8: displacement of each frame-0 pixel
        vc = visconf[0].float().cpu().numpy()  # T, 2, H8, W8: visibility, confidence
        tracks = np.zeros((T, len(pts0), 2), np.float32)
        vis = np.zeros((T, len(pts0)), np.float32)
        for t in range(T):
            f = np.ascontiguousarray(flows[t].transpose(1, 2, 0))
            tracks[t] = pts0 + _sample_flow(f, pts0)
            v = np.ascontiguousarray(vc[t, 0] * vc[t, 1])
            vis[t] = _sample_flow(np.stack([v, v], -1), pts0)[:, 0]
        if masks is not None:
            vis = vis * _mask_membership(tracks, masks)
        return tracks, np.clip(vis, 0, 1)


def _mask_membership(tracks: np.ndarray, masks: np.ndarray, margin: int = 3) -> np.ndarray:
    """(T, N) 1 where a track lies in its frame's dilated mask."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return np.stack([_inside_mask(tracks[t].astype(np.float64),
                                  cv2.dilate((masks[t] > 0.5).astype(np.uint8), k).astype(bool))
                     for t in range(len(tracks))]).astype(np.float32)
