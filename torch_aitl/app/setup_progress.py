"""What a long run says while nothing else shows: the set-up's progress and the teaching's time estimate.

A run's set-up (the world, the expert's target, the learner's initial fit, the teacher's pools)
takes well under a second on the car world and minutes on a large MDP with a discount near 1.
:class:`SetupProgress` is silent for the first seconds; after that it prints a line on stderr
every few seconds naming the part being built and the time so far, and a last line with the
set-up's time. :func:`teaching_estimate` is the line a run prints once its first steps have
been timed, when the rest would take minutes.
"""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

__all__ = ["SetupProgress", "teaching_estimate"]


class SetupProgress:
    """A context manager and ``progress`` callback of :func:`~torch_aitl.experiment.build_experiment`.

    ``after``: seconds of silence before the first line; ``every``: seconds between lines.
    """

    def __init__(self, *, enabled: bool = True, after: float = 5.0, every: float = 10.0,
                 stream: TextIO | None = None) -> None:
        self.enabled, self.after, self.every = enabled, after, every
        self.stream = stream if stream is not None else sys.stderr
        self.part = "world"
        self.printed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def __call__(self, part: str) -> None:
        self.part = part

    def __enter__(self) -> "SetupProgress":
        self.start = time.perf_counter()
        if self.enabled:
            self._thread = threading.Thread(target=self._tick, name="aitl-setup-progress", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self.printed and exc[0] is None:
            self._line(f"set-up: done in {time.perf_counter() - self.start:.0f} s")

    def _tick(self) -> None:
        wait = self.after
        while not self._stop.wait(wait):
            self._line(f"set-up: {self.part}... {time.perf_counter() - self.start:.0f} s")
            self.printed, wait = True, self.every

    def _line(self, text: str) -> None:
        print(text, file=self.stream, flush=True)


def teaching_estimate(seconds_so_far: float, steps_done: int, steps_left: int, *, at_least: float = 120.0) -> str | None:
    """The line to print for a teaching loop that took ``seconds_so_far`` for ``steps_done`` steps,
    if the ``steps_left`` would take ``at_least`` seconds or more (else ``None``).

    >>> teaching_estimate(3.0, 2, 100)
    'teaching: about 2.5 min more (1.5 s per step over the first 2 steps; 100 steps left)'
    """
    if steps_done <= 0 or steps_left <= 0:
        return None
    per_step = seconds_so_far / steps_done
    rest = per_step * steps_left
    if rest < at_least:
        return None
    shown = f"{rest / 60:.1f} min" if rest < 3600 else f"{rest / 3600:.1f} h"
    return f"teaching: about {shown} more ({per_step:.2g} s per step over the first {steps_done} steps; {steps_left} steps left)"
