"""Progress of a long command: a tqdm bar on a terminal, plain lines when piped.

A bar on a pipe or in a log is a stream of carriage returns; piped, the command prints one
line at every tenth of the work instead (``fzascan batch: 20/200 frames, 0 errors``), so a
log still says how far it got.
"""

from __future__ import annotations

from typing import Any, TextIO


class Progress:
    """``total`` units of work for ``label``; :meth:`update` after each, with the counts to
    show beside it (``errors=1``)."""

    def __init__(self, total: int, *, stream: TextIO, label: str, unit: str = "frame") -> None:
        self.total, self.done, self.stream = total, 0, stream
        self.label, self.unit = label, unit
        self._next_tenth = 1
        self._bar: Any = None
        if total and stream.isatty():
            from tqdm import tqdm  # only on a terminal

            self._bar = tqdm(total=total, unit=unit, file=stream, dynamic_ncols=True)

    def update(self, **counts: int) -> None:
        self.done += 1
        if self._bar is not None:
            self._bar.update(1)
            if counts:
                self._bar.set_postfix(counts, refresh=False)
        elif self.total and self.done * 10 >= self._next_tenth * self.total:
            self._next_tenth = self.done * 10 // self.total + 1
            extra = "".join(f", {v} {k}" for k, v in counts.items())
            print(
                f"{self.label}: {self.done}/{self.total} {self.unit}s{extra}",
                file=self.stream,
                flush=True,
            )

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
