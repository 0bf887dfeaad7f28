"""The stream's track, shared by the threads that read and change it.

A frame is given the track as it stands when the frame is taken (the intake's snapshot, in
frame order); the publisher adopts each finished scan's track (:func:`pipeline.live.next_track`);
the refine thread lands a job's outcome (:func:`pipeline.live.refined_track`); a settings
change drops it. :class:`TrackState` serialises these under one lock and remembers which
measurement the last tracked frame re-read (the refine scheduler's cue that the scene is still).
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

    def current(self) -> Track | None:
        with self._lock:
            return self._track

    def tracked_on(self) -> int | None:
        """The ``distance_sequence`` of the measurement the newest tracked frame re-read."""
        with self._lock:
            return self._tracked_on

    def adopt(self, live: LiveScan) -> bool:
        """Take a finished scan's track (frames in order); whether the frame re-read the
        tracked code (a still scene: a waiting refinement may now be due)."""
        with self._lock:
            track = self._track = next_track(self._track, live)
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
