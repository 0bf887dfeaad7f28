"""The stream's track, shared by the threads that read and change it.

A frame is given the track as it stands when the frame is taken (the intake's snapshot, in
frame order); the publisher adopts each finished scan's track (:func:`pipeline.live.next_track`);
the refine thread lands a job's outcome (:func:`pipeline.live.refined_track`); a settings
change drops it. :class:`TrackState` serialises these under one lock and remembers which
measurement the last tracked frame re-read (the refine scheduler's cue that the scene is still)
and the newest frame whose scan it adopted (:meth:`TrackState.snapshot`: a frame taken after
the scene changed, while the scans of the frames since are still in flight, must not take
a track of the scene before for its own).
"""

from __future__ import annotations

import threading

from fzascan.pipeline.live import LiveScan, Refined, Track, next_track, refined_track


class TrackState:
    """The current :class:`~fzascan.pipeline.live.Track` (``None``: no code tracked)."""

    def __init__(self, track: Track | None = None) -> None:
        self._lock = threading.Lock()
        self._track = track
        self._tracked_on: int | None = None  # the measurement the last tracked frame re-read
        self._adopted: int | None = None  # the newest frame whose scan was adopted

    def current(self) -> Track | None:
        with self._lock:
            return self._track

    def snapshot(self) -> tuple[Track | None, int | None]:
        """The current track and the sequence of the newest frame whose scan it was adopted
        from (``None``: none since the start or the last reset)."""
        with self._lock:
            return self._track, self._adopted

    def tracked_on(self) -> int | None:
        """The ``distance_sequence`` of the measurement the newest tracked frame re-read."""
        with self._lock:
            return self._tracked_on

    def adopt(self, live: LiveScan) -> bool:
        """Take a finished scan's track (frames in order); whether the frame re-read the
        tracked code (a still scene: a waiting refinement may now be due)."""
        with self._lock:
            track = self._track = next_track(self._track, live)
            sequence = live.result.sequence
            if sequence is not None and (self._adopted is None or sequence > self._adopted):
                self._adopted = sequence
            tracked = live.result.path == "tracked" and track is not None
            if track is not None and tracked:
                self._tracked_on = track.distance_sequence
            return tracked

    def land(self, measured: Track, refined: Refined, sequence: int | None) -> None:
        """Apply a refinement job's outcome for the measurement ``measured``."""
        with self._lock:
            self._track = refined_track(self._track, measured=measured, refined=refined, sequence=sequence)

    def reset(self, track: Track | None = None) -> None:
        """Start over from ``track`` (``None``: the next frame is scanned afresh)."""
        with self._lock:
            self._track = track
            self._adopted = None
