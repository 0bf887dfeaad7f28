"""Process-wide settings a running worker needs, applied on start and restored on stop.

The interpreter's switch interval and the FFT backend belong to the whole process, not to
one worker: :class:`ProcessTuning` is the one place that changes them, remembers what they
were, and puts them back, so a worker stopped inside a longer-lived process (tests, an
embedding application, a benchmark) leaves it as it found it.
"""

from __future__ import annotations

import sys
import threading

from fzascan.pipeline import operators


class ProcessTuning:
    """``switch_interval_s``: the interpreter's switch interval while applied, only ever
    lowered (``None``: left alone). ``fft_backend``: the FFT implementation while applied
    (:func:`~fzascan.pipeline.operators.set_fft_backend`; ``None``: left alone).

    :meth:`restore` puts back each value :meth:`apply` changed, unless something else has
    changed it since (that change is left in place). Both are idempotent."""

    def __init__(self, switch_interval_s: float | None = None, fft_backend: str | None = None) -> None:
        self.switch_interval_s = switch_interval_s
        self.fft_backend = fft_backend
        self._lock = threading.Lock()
        self._switch: tuple[float, float] | None = None  # (before, set)
        self._fft: tuple[str, str] | None = None

    @property
    def applied(self) -> bool:
        with self._lock:
            return self._switch is not None or self._fft is not None

    def apply(self) -> None:
        with self._lock:
            if self.switch_interval_s is not None and self._switch is None:
                before = sys.getswitchinterval()
                if before > self.switch_interval_s:
                    sys.setswitchinterval(self.switch_interval_s)
                    self._switch = (before, sys.getswitchinterval())
            if self.fft_backend is not None and self._fft is None:
                before_fft = operators.FFT_BACKEND
                self._fft = (before_fft, operators.set_fft_backend(self.fft_backend))

    def restore(self) -> None:
        with self._lock:
            switch, self._switch = self._switch, None
            fft, self._fft = self._fft, None
            if switch is not None and sys.getswitchinterval() == switch[1]:
                sys.setswitchinterval(switch[0])
            if fft is not None and operators.FFT_BACKEND == fft[1]:
                operators.set_fft_backend(fft[0])
