"""Background jobs: slow designs (a detuned notch's search, a sea's convex shaping) run
off the control loop and come back as values, installed at a tick fixed by the tick
they were started on.

The executor is injected by whoever owns the threads (the onboard loop, which shuts it
down); this package starts none. A job is handed everything it reads by value (a
:class:`~controller.adaptive.central.CentralLoop` snapshot and plain numbers) and
writes nothing shared. Its result is taken at the tick ``started + delay``:

- ``wait=True`` (lockstep and simulated time): the loop waits for the job there if it
  must, so two runs of the same configuration decide the same commands whatever the
  threads do;
- ``wait=False`` (real time, where nothing may hold a tick): at that tick if the job is
  done, else at the first tick after it is done.

Without an executor a job runs inline when started (the offline sweep's setting).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Executor, Future
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True, slots=True)
class Job:
    """A job under way: its future, the tick it started on and the tick it is due."""

    what: str
    future: Future[Any]
    started: int
    due: int


@dataclass(frozen=True, slots=True)
class Outcome:
    """A finished job: its result, or the exception it raised (``error``)."""

    job: Job
    result: Any = None
    error: BaseException | None = None


class Background:
    """Where a controller's slow designs run (see the module's docstring).

    Parameters
    ----------
    executor : runs the jobs; None: every job runs inline, at once.
    wait : take each result exactly at its due tick, waiting if need be.
    delay_ticks : ticks between a job's start and the tick its result is due (>= 1).
    """

    __slots__ = ("delay_ticks", "executor", "wait")

    def __init__(
        self, executor: Executor | None = None, *, wait: bool = True, delay_ticks: int = 1
    ) -> None:
        if delay_ticks < 1:
            raise ValueError("a background job's delay must be at least one tick")
        self.executor = executor  #: None: inline
        self.wait = wait  #: lockstep: the result lands exactly at its due tick
        self.delay_ticks = delay_ticks  #: start to due, in ticks

    @property
    def inline(self) -> bool:
        """Jobs run at once, on the caller's thread."""
        return self.executor is None

    def start(self, what: str, clock: int, fn: Callable[..., Any], *args: Any) -> Job:
        """Submit ``fn(*args)``; due ``delay_ticks`` after ``clock``. Not inline only."""
        assert self.executor is not None, "an inline job is a plain call"
        return Job(what, self.executor.submit(fn, *args), clock, clock + self.delay_ticks)

    def take(self, job: Job, clock: int) -> Outcome | None:
        """The job's outcome if it is to be installed at this tick, else None."""
        if clock < job.due:
            return None
        if not self.wait and not job.future.done():
            return None
        try:
            return Outcome(job, job.future.result())
        except Exception as exc:  # a failed design keeps the loop as it is: said once
            return Outcome(job, error=exc)
