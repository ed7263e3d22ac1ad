"""Background jobs with progress and cooperative cancel, shared by Blender operators and batch.

A job function takes a :class:`JobContext` as its first argument, calls
``ctx.progress(...)`` now and then (which raises :class:`Cancelled` once cancel was
asked) and returns its result.  ``Job.start()`` runs it in a daemon-free worker thread;
``Job.run()`` runs it synchronously on the caller's thread (batch).  Nothing here
touches bpy: the caller applies the result on its main thread.
"""
from __future__ import annotations

import threading
import time
import traceback
from dataclasses import dataclass, field
from typing import Any, Callable, Optional

from .errors import Cancelled


def eta_seconds(elapsed: float, fraction: float, min_fraction: float = 0.02) -> Optional[float]:
    """Seconds left if the rest goes as fast as the part done so far (None before ``min_fraction``)."""
    if not (fraction >= min_fraction) or elapsed <= 0:
        return None
    return max(0.0, elapsed * (1.0 - min(fraction, 1.0)) / fraction)


def format_seconds(s: Optional[float]) -> str:
    """'0:42', '12:05', '1:02:03' ('?' for None)."""
    if s is None:
        return "?"
    s = int(round(s))
    h, m = divmod(s, 3600)
    m, sec = divmod(m, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m}:{sec:02d}"


@dataclass
class Progress:
    stage: str = ""
    iteration: int = 0
    total: int = 0
    loss: Optional[float] = None
    message: str = ""
    fraction: float = 0.0  # overall 0..1
    losses: dict = field(default_factory=dict)  # latest named loss terms
    elapsed: float = 0.0  # seconds since the job started

    def eta(self) -> Optional[float]:
        """Seconds left (None until enough is done to tell): the one estimate batch and the panel show."""
        return eta_seconds(self.elapsed, self.fraction)

    def timing(self) -> str:
        """'0:12 elapsed, about 0:40 left'."""
        eta = self.eta()
        left = f", about {format_seconds(eta)} left" if eta is not None else ""
        return f"{format_seconds(self.elapsed)} elapsed{left}"

    def line(self) -> str:
        """One progress line: stage, iteration, loss, elapsed and ETA, message."""
        it = f" {self.iteration}/{self.total}" if self.total else ""
        loss = "" if self.loss is None else f" loss {self.loss:.4g}"
        msg = f" {self.message}" if self.message else ""
        return f"{self.stage}{it}{loss} ({self.timing()}){msg}"


class SpanContext:
    """A job context seen by one part of a job: the part's own 0..1 fraction (given, or iteration / total) is
    mapped into [lo, hi] of the whole, so the overall fraction, and with it the ETA, moves inside the part. It never
    goes back: a part whose sub-steps each count their own iterations holds at its furthest point."""

    def __init__(self, ctx, lo: float, hi: float, prefix: str = ""):
        self._ctx, self.lo, self.hi, self.prefix = ctx, lo, hi, prefix
        self._furthest = lo

    @property
    def cancelled(self) -> bool:
        return self._ctx.cancelled

    def check_cancel(self) -> None:
        self._ctx.check_cancel()

    def warn(self, message: str) -> None:
        self._ctx.warn(f"{self.prefix}{message}")

    def progress(self, stage: str, iteration: int = 0, total: int = 0, loss: float | None = None,
                 message: str = "", fraction: float | None = None, losses: dict | None = None) -> None:
        if fraction is None and total:
            fraction = iteration / total
        f = None
        if fraction is not None:
            f = max(self._furthest, self.lo + (self.hi - self.lo) * max(0.0, min(1.0, float(fraction))))
            self._furthest = f
        self._ctx.progress(f"{self.prefix}{stage}", iteration, total, loss=loss, message=message, fraction=f,
                           losses=losses)


def stage_spans(stages, weights: dict) -> dict:
    """{stage: (lo, hi)}: consecutive spans of 0..1, each as wide as its share of ``weights`` among ``stages``."""
    total = sum(weights[s] for s in stages) or 1.0
    spans, lo = {}, 0.0
    for s in stages:
        hi = lo + weights[s] / total
        spans[s] = (lo, hi)
        lo = hi
    return spans


class JobContext:
    """Handed to the job function: report progress, check for cancel."""

    def __init__(self, job: "Job"):
        self._job = job

    @property
    def cancelled(self) -> bool:
        return self._job._cancel.is_set()

    def check_cancel(self) -> None:
        if self._job._cancel.is_set():
            raise Cancelled("cancelled by the user")

    def progress(self, stage: str, iteration: int = 0, total: int = 0, loss: float | None = None,
                 message: str = "", fraction: float | None = None, losses: dict | None = None) -> None:
        with self._job._lock:
            p = self._job._progress
            p.stage, p.iteration, p.total, p.loss, p.message = stage, iteration, total, loss, message
            if fraction is not None:
                p.fraction = float(fraction)
            if losses is not None:
                p.losses = dict(losses)
            p.elapsed = time.time() - self._job.started_at if self._job.started_at else 0.0
        if self._job.on_progress is not None:
            self._job.on_progress(self._job.progress)
        self.check_cancel()

    def warn(self, message: str) -> None:
        with self._job._lock:
            self._job.warnings.append(message)


class Job:
    """One unit of long work: start / progress / cancel / result."""

    def __init__(self, fn: Callable[..., Any], *args, name: str = "job", **kwargs):
        self.fn, self.args, self.kwargs, self.name = fn, args, kwargs, name
        self._cancel = threading.Event()
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._progress = Progress()
        self._thread: Optional[threading.Thread] = None
        self._result: Any = None
        self.error: Optional[BaseException] = None
        self.error_traceback: str = ""
        self.warnings: list = []
        self.on_progress: Optional[Callable[[Progress], None]] = None
        self.started_at = 0.0
        self.finished_at = 0.0

    # -- lifecycle -------------------------------------------------------------------------
    def _body(self):
        self.started_at = time.time()
        try:
            self._result = self.fn(JobContext(self), *self.args, **self.kwargs)
        except BaseException as e:  # noqa: BLE001 - stored and re-raised by result()
            self.error = e
            self.error_traceback = traceback.format_exc()
        finally:
            self.finished_at = time.time()
            self._done.set()

    def start(self) -> "Job":
        if self._thread is not None:
            raise RuntimeError("job already started")
        self._thread = threading.Thread(target=self._body, name=f"animamimic-{self.name}")
        self._thread.start()
        return self

    def run(self) -> Any:
        """Run synchronously on this thread and return the result (raises the job's error)."""
        self._body()
        return self.result()

    def cancel(self) -> None:
        self._cancel.set()

    def join(self, timeout: float | None = None) -> bool:
        if self._thread is not None:
            self._thread.join(timeout)
        return self._done.is_set()

    # -- state ---------------------------------------------------------------------------
    @property
    def done(self) -> bool:
        return self._done.is_set()

    @property
    def cancelled(self) -> bool:
        return isinstance(self.error, Cancelled)

    @property
    def progress(self) -> Progress:
        with self._lock:
            p = self._progress
            elapsed = time.time() - self.started_at if (self.started_at and not self.finished_at) else p.elapsed
            return Progress(p.stage, p.iteration, p.total, p.loss, p.message, p.fraction, dict(p.losses), elapsed)

    @property
    def seconds(self) -> float:
        end = self.finished_at or time.time()
        return end - self.started_at if self.started_at else 0.0

    def result(self) -> Any:
        if not self._done.is_set():
            raise RuntimeError("job has not finished")
        if self.error is not None:
            raise self.error
        return self._result


_ACTIVE: list = []
_ACTIVE_LOCK = threading.Lock()


def track(job: Job) -> Job:
    """Remember a started job so :func:`stop_all` can cancel and join it (add-on unregister, exit)."""
    with _ACTIVE_LOCK:
        _ACTIVE[:] = [j for j in _ACTIVE if not j.done]
        _ACTIVE.append(job)
    return job


def stop_all(timeout: float = 30.0) -> bool:
    """Cancel and join every tracked job; True when none is left running."""
    with _ACTIVE_LOCK:
        jobs = list(_ACTIVE)
    for j in jobs:
        j.cancel()
    ok = all(j.join(timeout) for j in jobs)
    with _ACTIVE_LOCK:
        _ACTIVE[:] = [j for j in _ACTIVE if not j.done]
    return ok
