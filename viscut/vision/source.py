"""Image sources: image files, video files and cameras through OpenCV, and offline tracking.

``open_video(spec)``: a path to a video file, or an integer camera index ("0"). Frames are BGR
uint8 as OpenCV delivers them.
"""

from __future__ import annotations

import csv
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import RunFailed, not_a_file
from .markers import DetectorConfig, Tracker, detect

__all__ = ["open_video", "frames", "track_video", "BadSource"]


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


def track_video(spec: str, out_csv: Path, n_red: int | None = None, n_green: int | None = None,
                gate: float = 15.0, config: DetectorConfig = DetectorConfig()) -> int:
    """Detect and track the red and green markers through a video; write
    ``frame,t,colour,id,u,v,visible`` rows (NaN u, v when missing). Returns the frame count.

    Identities are fixed on the first frame in which the expected number of markers of a
    colour is seen (the count defaults to the number found in the first frame), in order of
    increasing u (then v); see :class:`~viscut.vision.markers.Tracker`.
    """
    cap = open_video(spec)
    trackers: dict[str, Tracker] = {}
    want = {"red": n_red, "green": n_green}
    n = 0
    rows = []
    for k, (t, img) in enumerate(frames(cap)):
        det = detect(img, config)
        for col in ("red", "green"):
            pts = det.points(col)
            if col not in trackers:
                cnt = want[col] if want[col] is not None else len(pts)
                if cnt == 0:
                    continue
                trackers[col] = Tracker(cnt, gate=gate)
            uv, vis = trackers[col].update(t, pts)
            for i in range(trackers[col].n):
                rows.append((k, f"{t:.6f}", col, i, f"{uv[i, 0]:.4f}", f"{uv[i, 1]:.4f}", int(vis[i])))
        n += 1
    cap.release()
    if n == 0:
        raise BadSource(f"VIDEO: {spec}: no frames could be read")
    try:
        with open(out_csv, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(["frame", "t", "colour", "id", "u", "v", "visible"])
            w.writerows(rows)
    except OSError as e:
        raise RunFailed(f"--out: {out_csv}: {e.strerror}") from e
    return n
