"""The stage-1 objective's evaluation over every frame batch (:func:`evaluate`) and the lr schedule
(:func:`lr_factor`): shared by fit/stage1.py and fit/body_init.py, below both."""
from __future__ import annotations

import math

import torch

from .losses import VertexLoss, reg_from_rotations
from .params import JointParams, RigModel


def lr_factor(it: int, total: int, warmup: int, decay: float) -> float:
    """Multiplier of the base lr at iteration ``it``: linear warm-up then cosine to ``decay``."""
    if warmup > 0 and it < warmup:
        return (it + 1) / (warmup + 1)
    span = max(1, total - warmup - 1)
    p = min(1.0, max(0.0, (it - warmup) / span))
    return decay + (1.0 - decay) * 0.5 * (1.0 + math.cos(math.pi * p))


def evaluate(model: RigModel, params: JointParams, loss_fn: VertexLoss, parents, theta_hat: float,
             w_reg: float, batches, n_frames: int, backward: bool, ctx=None, render_terms: bool = True,
             priors: tuple = (), clip_priors: tuple = ()):
    """Total loss and unweighted terms over all batches; accumulates gradients when ``backward``.

    ``priors`` are evaluated per batch on its posed vertices; ``clip_priors`` couple all frames,
    so they are evaluated once on the whole clip's rotations and skinning matrices (no rendering).
    """
    total, terms = [], {}  # detached 0-d tensors, read back with one host sync at the end
    if clip_priors:
        with torch.set_grad_enabled(backward):
            R = params.rotations()
            M = model.skinning(R, params.translations())
            values = {p.name: p(model, R, M) for p in clip_priors}
            loss = sum(p.weight * values[p.name] for p in clip_priors)
        if backward:
            loss.backward()
        total.append(loss.detach())
        for k, v in values.items():
            terms.setdefault(k, []).append(v.detach())
    for s, e, c in batches:
        if ctx is not None and hasattr(ctx, "check_cancel"):
            ctx.check_cancel()
        sl = slice(s - c, e)
        with torch.set_grad_enabled(backward):
            R, t = params.rotations(sl), params.translations(sl)
            M = model.skinning(R, t)  # (T', J, 4, 4), also used by the rigid depth anchor
            verts = model.vertices(R, t, M)
            loss, bt = loss_fn(verts, torch.arange(s - c, e), context=c, n_total=n_frames, render_terms=render_terms)
            if w_reg > 0:
                reg = reg_from_rotations(R[c:], theta_hat, parents, reduction="sum") / n_frames
                bt["reg"] = reg.detach()
                loss = loss + w_reg * reg
            for prior in priors:  # an ``indexed`` prior (fit/medial.py) also takes the frame indices and the phase
                pv = (prior(verts, M, c, torch.arange(s - c, e), render_terms) if getattr(prior, "indexed", False)
                      else prior(verts, M, c)) / n_frames
                bt[prior.name] = pv.detach()
                loss = loss + prior.weight * pv
        if backward:
            loss.backward()
        total.append(loss.detach())
        for k, v in bt.items():
            terms.setdefault(k, []).append(torch.as_tensor(v, device=loss.device).reshape(()))
    return _read_back(total, terms)


def _read_back(total: list, terms: dict):
    """(float sum of ``total``, {name: float sum}) from lists of 0-d tensors, in one device-to-host copy.

    The sums run in Python floats in list order, exactly as reading each term with ``float()`` would."""
    names = list(terms)
    flat = total + [v for k in names for v in terms[k]]
    if not flat:
        return 0.0, {}
    vals = torch.stack([v.reshape(()).to(torch.float64) for v in flat]).tolist()
    out_total = sum(vals[:len(total)], 0.0)
    out_terms, i = {}, len(total)
    for k in names:
        n = len(terms[k])
        out_terms[k] = sum(vals[i:i + n], 0.0)
        i += n
    return out_total, out_terms
