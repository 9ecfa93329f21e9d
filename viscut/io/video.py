"""Cameras, video files and recordings as frame sources (OpenCV's ``VideoCapture``), and
offline marker tracking through a video (``viscut track``).

``open_video(spec)``: a path to a video file, or an integer camera index ("0"). Frames are BGR
uint8 as OpenCV delivers them and the detector takes them.
"""

from __future__ import annotations

from dataclasses import dataclass

import csv
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from viscut.errors import RunFailed, not_a_file
from viscut.controller.vision.markers import DetectorConfig, Tracker, detect
from viscut.io.base import Frame, JointState

__all__ = ["open_video", "frames", "track_video", "BadSource", "VideoCamera", "RecordingPlayer"]


class BadSource(ValueError):
    """A missing, unreadable or empty image/video source (bad input: exit code 2)."""


def _quiet_opencv() -> None:
    """OpenCV's backends log probing failures to stderr; our own one-line errors say what went
    wrong, so keep only OpenCV's errors."""
    try:
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except AttributeError:  # pragma: no cover - older builds
        pass


def open_video(spec: str) -> cv2.VideoCapture:
    """Open a video file or a camera (integer index). Raises :class:`BadSource`."""
    _quiet_opencv()
    if spec.isdigit():
        cap = cv2.VideoCapture(int(spec))
        if not cap.isOpened():
            raise BadSource(f"VIDEO: camera {spec} could not be opened")
        return cap
    p = Path(spec)
    if not p.is_file():
        raise BadSource(f"VIDEO: {spec}: " + not_a_file(spec, "a video"))
    cap = cv2.VideoCapture(str(p))
    if not cap.isOpened():
        raise BadSource(f"VIDEO: {spec}: not a readable video")
    return cap


def frames(cap: cv2.VideoCapture) -> Iterator[tuple[float, NDArray[np.uint8]]]:
    """(time in s, frame) until the source ends. Time from the container's frame rate (or the
    frame index / 30 if it gives none)."""
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    k = 0
    while True:
        ok, img = cap.read()
        if not ok:
            return
        yield k / fps, img
        k += 1


@dataclass(frozen=True)
class TrackSummary:
    """What :func:`track_video` found: the frames read, and per colour the share of the frames
    in which each tracked marker was seen (a colour never found has no entry)."""

    frames: int
    seen: dict[str, list[float]]

    def short_of(self, want: dict[str, int | None]) -> list[str]:
        """The colours asked for (``want[colour]`` markers) whose markers were not all seen in
        half the frames or more, each with the reason."""
        out = []
        for col, n in want.items():
            if n is None:
                continue
            sh = self.seen.get(col, [])
            ok = sum(1 for x in sh if x >= 0.5)
            if ok < n:
                best = ", ".join(f"{100 * x:.0f} %" for x in sh) or "none"
                out.append(f"{col}: {ok} of {n} markers seen in half the frames or more (seen: {best})")
        return out


def _source_frames(spec: str) -> Iterator[tuple[float, NDArray[np.uint8]]]:
    """(t, image) of a video file, a camera index or ``recording:DIR``."""
    if spec.startswith("recording:"):
        player = RecordingPlayer(spec.split(":", 1)[1])
        while (fr := player.grab()) is not None:
            yield fr.t, fr.image
        return
    cap = open_video(spec)
    try:
        yield from frames(cap)
    finally:
        cap.release()


def track_video(
    spec: str,
    out_csv: Path,
    n_red: int | None = None,
    n_green: int | None = None,
    gate: float = 15.0,
    config: DetectorConfig = DetectorConfig(),
) -> TrackSummary:
    """Detect and track the red and green markers through a video, a camera or a recording
    (``recording:DIR``); write ``frame,t,colour,id,u,v,visible`` rows (NaN u, v when missing).

    Identities are fixed on the first frame in which the expected number of markers of a
    colour is seen (the count defaults to the number found in the first frame), in order of
    increasing u (then v); see :class:`~viscut.controller.vision.markers.Tracker`.
    """
    trackers: dict[str, Tracker] = {}
    want = {"red": n_red, "green": n_green}
    n = 0
    rows = []
    seen: dict[str, NDArray[np.float64]] = {}
    for k, (t, img) in enumerate(_source_frames(spec)):
        det = detect(img, config)
        for col in ("red", "green"):
            pts = det.points(col)
            if col not in trackers:
                n_want = want[col]
                cnt = len(pts) if n_want is None else n_want
                if cnt == 0:
                    continue
                trackers[col] = Tracker(cnt, gate=gate)
                seen[col] = np.zeros(cnt)
            uv, vis = trackers[col].update(t, pts)
            seen[col] += vis
            for i in range(trackers[col].n):
                rows.append((k, f"{t:.6f}", col, i, f"{uv[i, 0]:.4f}", f"{uv[i, 1]:.4f}", int(vis[i])))
        n += 1
    if n == 0:
        raise BadSource(f"VIDEO: {spec}: no frames could be read")
    try:
        with open(out_csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "t", "colour", "id", "u", "v", "visible"])
            w.writerows(rows)
    except OSError as e:
        raise RunFailed(f"--out: {out_csv}: {e.strerror}") from e
    return TrackSummary(n, {c: [float(x) / n for x in v] for c, v in seen.items()})


class VideoCamera:
    """The :class:`~viscut.io.base.FrameSource` Protocol through OpenCV's ``VideoCapture``: a
    camera index (``"0"``), a stream URL (``rtsp://...``, ``http://...``) or a video file.

    A live camera's frame is timed at the moment ``read`` returns it, less ``latency`` s (a USB
    camera delivers a frame 30-60 ms after its exposure; the capture time is what the
    controller needs). A file's frames are timed by the container's clock
    (``CAP_PROP_POS_MSEC``), from ``t0``; ``realtime=True`` paces them at that clock, as a
    camera would deliver them.
    """

    def __init__(
        self,
        spec: str,
        latency: float = 0.0,
        realtime: bool = False,
        t0: float = 0.0,
        clock: Callable[[], float] = time.monotonic,
    ):
        if not latency >= 0:
            raise BadSource(f"--camera: latency must be >= 0 s, got {latency}")
        self.spec = spec
        self.live = spec.isdigit() or "://" in spec
        if "://" in spec:
            _quiet_opencv()
            self.cap = cv2.VideoCapture(spec)
            if not self.cap.isOpened():
                raise BadSource(f"--camera: {spec}: the stream could not be opened")
        else:
            self.cap = open_video(spec)
        self.latency = float(latency)
        self.realtime = bool(realtime)
        self.t0 = float(t0)
        self.clock = clock
        self._start: float | None = None
        self._k = 0
        self._fps = self.cap.get(cv2.CAP_PROP_FPS) or 30.0
        self._ended = False
        w = int(self.cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(self.cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        self._size = (w, h)

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    @property
    def ended(self) -> bool:
        """A file read to its end, or the capture released."""
        return self._ended

    @property
    def dropped(self) -> int:
        return 0

    def grab(self, timeout: float = 1.0) -> Frame | None:
        """The next frame (BGR, as OpenCV and the detector use), or None at the end of a file or
        when ``read`` fails."""
        if self._ended:
            return None
        ok, img = self.cap.read()
        if not ok or img is None:
            self._ended = not self.live
            return None
        if self.live:
            return Frame(self.clock() - self.latency, img)
        ms = self.cap.get(cv2.CAP_PROP_POS_MSEC)
        t_file = ms * 1e-3 if ms and ms > 0 else self._k / self._fps
        if self._k == 0:
            # POS_MSEC is the position after the read in some builds: time frames by their index
            self._msec_after = ms > 0
        t_file = self._k / self._fps if getattr(self, "_msec_after", False) else t_file
        self._k += 1
        if self.realtime:
            if self._start is None:
                self._start = self.clock() - t_file
            wait = self._start + t_file - self.clock()
            if wait > 0:
                time.sleep(wait)
        return Frame(self.t0 + t_file, img)

    def close(self) -> None:
        self._ended = True
        self.cap.release()


class RecordingPlayer:
    """The :class:`~viscut.io.base.FrameSource` Protocol over a recording folder (``viscut run
    --record``; :mod:`viscut.recording`): each frame with its capture time and the joint
    reading at capture. ``realtime=True`` paces the frames at their capture times."""

    def __init__(self, folder: Path | str, realtime: bool = False, clock: Callable[[], float] = time.monotonic):
        from viscut.recording import _read_frames

        self.folder = Path(folder)
        self.files, self.t, self.q = _read_frames(self.folder)
        self.realtime = realtime
        self.clock = clock
        self._k = 0
        self._start: float | None = None
        first = cv2.imread(str(self.folder / self.files[0]), cv2.IMREAD_COLOR)
        if first is None:
            raise BadSource(f"--camera: {self.folder / self.files[0]}: missing or not an image")
        self._size = (first.shape[1], first.shape[0])

    @property
    def size(self) -> tuple[int, int]:
        return self._size

    def __len__(self) -> int:
        return len(self.files)

    @property
    def ended(self) -> bool:
        return self._k >= len(self.files)

    @property
    def dropped(self) -> int:
        return 0

    def grab(self, timeout: float = 1.0) -> Frame | None:
        if self._k >= len(self.files):
            return None
        k = self._k
        self._k += 1
        img = cv2.imread(str(self.folder / self.files[k]), cv2.IMREAD_COLOR)
        if img is None:
            raise BadSource(f"--camera: {self.folder / self.files[k]}: missing or not an image")
        t = float(self.t[k])
        if self.realtime:
            if self._start is None:
                self._start = self.clock() - t
            wait = self._start + t - self.clock()
            if wait > 0:
                time.sleep(wait)
        q = self.q[k].copy()
        return Frame(t, img, JointState(t, q, np.zeros_like(q)))

    def close(self) -> None:
        self._k = len(self.files)
