"""Aten ops and host synchronisations of a piece of code, counted on the CPU (a TorchDispatchMode).

Each aten op is at least one kernel launch on CUDA; a host synchronisation is an op whose
result the host must wait for there: a scalar read (``aten::_local_scalar_dense``: ``.item()``,
``float(t)``, ``bool(t)``), a data-dependent shape (``nonzero``, ``masked_select``, ``unique``,
``repeat_interleave`` without ``output_size``), a boolean-mask index (``t[mask]``) or a
``Tensor.tolist()`` read.  Used by benchmarks/stage1_ops.py and the tests that bound them.
"""
from __future__ import annotations

import collections
import sys
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "_unique2", "unique_dim", "unique_consecutive",
            "_unique", "nonzero_static_fallback"}


def _is_bool_index(func, args) -> bool:
    if func.__name__ not in ("index.Tensor", "index_put_.default", "index_put.default"):
        return False
    idx = args[1] if len(args) > 1 else ()
    return any(torch.is_tensor(i) and i.dtype == torch.bool for i in (idx or ()) if i is not None)


class OpCounter(TorchDispatchMode):
    """Counts aten ops, host syncs, and the engine module (file) each forward op came from."""

    def __init__(self, attribute: bool = True):
        super().__init__()
        self.ops = collections.Counter()
        self.syncs = collections.Counter()
        self.where = collections.Counter()
        self.sync_where = collections.Counter()
        self.attribute = attribute

    def __enter__(self):
        real, counter = torch.Tensor.tolist, self

        def tolist(t):  # a device-to-host read that dispatches no aten op on the CPU
            counter.syncs["tolist"] += 1
            if counter.attribute:
                origin, line = counter._origin()
                counter.sync_where[f"{origin}:{line} tolist"] += 1
            return real(t)

        self._real_tolist = real
        torch.Tensor.tolist = tolist
        return super().__enter__()

    def __exit__(self, *exc):
        torch.Tensor.tolist = self._real_tolist
        return super().__exit__(*exc)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = func.overloadpacket.__name__
        self.ops[name] += 1
        sync = name if name in SYNC_OPS else None
        if name == "repeat_interleave" and kwargs.get("output_size") is None:
            sync = "repeat_interleave"
        elif _is_bool_index(func, args):
            sync = "bool_index"
        if sync:
            self.syncs[sync] += 1
        if self.attribute:
            origin, line = self._origin()
            self.where[origin] += 1
            if sync:
                self.sync_where[f"{origin}:{line} {sync}"] += 1
        return func(*args, **kwargs)

    @staticmethod
    def _origin() -> str:
        f = sys._getframe(2)
        while f is not None:
            fn = f.f_code.co_filename
            if "animamimic_addon" in fn and "torch" not in fn and not fn.endswith("opcount.py"):
                return f"{Path(fn).parent.name}/{Path(fn).name}:{f.f_code.co_name}", f.f_lineno
            f = f.f_back
        return "backward", 0  # the autograd engine: no engine frame on the stack

    def summary(self) -> dict:
        return {"ops": int(sum(self.ops.values())), "syncs": int(sum(self.syncs.values())),
                "syncs_by_kind": dict(self.syncs.most_common()),
                "top_ops": dict(self.ops.most_common(15)),
                "by_origin": dict(self.where.most_common(20)), "syncs_by_origin": dict(self.sync_where.most_common())}
