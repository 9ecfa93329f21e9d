"""``viscut camera``: are the markers seen, and how well, under this camera and this light?

Frames from the camera (or a video, a recording, the simulated camera) are run through the
controller's detector with the scenario's ``[vision]`` colours. For each colour it reports
how many markers are found against how many the scenario has, their image sizes, and where
their pixels' hue, saturation and value lie against the colour's ranges (the margin: how far
the markers' least saturated, darkest pixels are from being lost), with a ``[vision]`` range
that fits the light at hand. One frame is written with the detections drawn on it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

import cv2
import numpy as np
from numpy.typing import NDArray

from viscut.controller.vision.markers import ColourRange, DetectorConfig, Detections, detect

__all__ = ["ColourCheck", "check_frames", "frames_of", "annotate"]

#: how far the suggested ranges reach beyond the markers' own pixels (hue, sat/val)
HUE_SLACK, SV_SLACK = 4, 30


@dataclass(frozen=True)
class ColourCheck:
    """One colour over the frames checked."""

    name: str
    expected: int
    found: int  # the median over the frames
    area: tuple[float, float, float]  # px: min, median, max over the markers found
    hue: tuple[int, int]  # the markers' pixels' hue, 5th-95th percentile (OpenCV 0-179)
    sat: tuple[int, int]
    val: tuple[int, int]
    sat_margin: int  # the 5th percentile's saturation above the range's low end
    val_margin: int
    suggested: dict  # a ``[vision.<name>]`` table for this light

    @property
    def ok(self) -> bool:
        return self.found >= self.expected

    def line(self, rng: ColourRange) -> str:
        hues = ", ".join(f"{a}-{b}" for a, b in rng.hues)
        return (
            f"{self.name}: {self.found} found of {self.expected}, area {self.area[0]:.0f}-{self.area[2]:.0f} px "
            f"(median {self.area[1]:.0f}); hue {self.hue[0]}-{self.hue[1]} (range {hues}), saturation "
            f"{self.sat[0]}-{self.sat[1]} (from {rng.sat[0]}: margin {self.sat_margin}), value {self.val[0]}-"
            f"{self.val[1]} (from {rng.val[0]}: margin {self.val_margin})"
        )


def frames_of(spec: str, limit: int) -> Iterator[NDArray[np.uint8]]:
    """Up to ``limit`` images of a camera index, a stream, a video file or ``recording:DIR``."""
    from viscut.io.video import RecordingPlayer, VideoCamera

    src = RecordingPlayer(spec.split(":", 1)[1]) if spec.startswith("recording:") else VideoCamera(spec)
    try:
        for _ in range(limit):
            fr = src.grab(timeout=2.0)
            if fr is None:
                return
            yield fr.image
    finally:
        src.close()


def _pixels(hsv: NDArray[np.uint8], rng: ColourRange, u: float, v: float, area: float) -> NDArray[np.uint8]:
    """The pixels of the marker at (u, v) that pass the colour's test: those within its
    radius."""
    r = max(1.0, float(np.sqrt(area / np.pi)))
    h, w = hsv.shape[:2]
    x0, x1 = max(int(u - r - 1), 0), min(int(u + r + 2), w)
    y0, y1 = max(int(v - r - 1), 0), min(int(v + r + 2), h)
    sub = hsv[y0:y1, x0:x1].reshape(-1, 3)
    yy, xx = np.mgrid[y0:y1, x0:x1]
    near = ((xx - u) ** 2 + (yy - v) ** 2).ravel() <= r * r
    H, S, V = sub[:, 0].astype(int), sub[:, 1].astype(int), sub[:, 2].astype(int)
    in_hue = np.zeros(len(sub), bool)
    for a, b in rng.hues:
        in_hue |= (H >= a) & (H <= b)
    ok = near & in_hue & (S >= rng.sat[0]) & (S <= rng.sat[1]) & (V >= rng.val[0]) & (V <= rng.val[1])
    return sub[ok]


def _unwrap(h: NDArray[np.int_], rng: ColourRange) -> NDArray[np.int_]:
    """Hues of a colour whose range wraps around 0 (red) as one interval: the high ones below 0."""
    wraps = any(a == 0 for a, _ in rng.hues) and any(b == 179 for _, b in rng.hues)
    return np.where(h > 90, h - 180, h) if wraps else h


def _suggest(h: NDArray[np.int_], s: NDArray[np.int_], v: NDArray[np.int_], rng: ColourRange) -> dict:
    """The colour's range widened, where the markers' pixels come near its edges, to keep
    them all with some slack (never narrowed: a marker in the blade's shadow is darker than
    the ones a check sees)."""
    lo, hi = int(np.min(h)) - HUE_SLACK, int(np.max(h)) + HUE_SLACK
    hues = [list(x) for x in rng.hues]
    if lo < 0:  # the markers' hues wrap around 0
        hues = [
            [0, max(hi, *(b for a, b in rng.hues if a == 0))],
            [min(180 + lo, *(a for a, b in rng.hues if b == 179)), 179],
        ]
    elif not any(a <= lo and hi <= b for a, b in rng.hues):
        hues = [[min(lo, *(a for a, _ in rng.hues)), min(max(hi, *(b for _, b in rng.hues)), 179)]]
    return {
        "hues": hues,
        "sat": [min(rng.sat[0], max(int(np.min(s)) - SV_SLACK, 0)), 255],
        "val": [min(rng.val[0], max(int(np.min(v)) - SV_SLACK, 0)), 255],
    }


def check_frames(
    images: Iterable[NDArray[np.uint8]], config: DetectorConfig, expected: dict[str, int]
) -> tuple[list[ColourCheck], NDArray[np.uint8] | None, Detections | None, int]:
    """Each colour over the images (:class:`ColourCheck`), the last image with its
    detections, and how many images were read."""
    counts: dict[str, list[int]] = {c.name: [] for c in config.colours}
    areas: dict[str, list[float]] = {c.name: [] for c in config.colours}
    pix: dict[str, list[NDArray[np.uint8]]] = {c.name: [] for c in config.colours}
    last, last_det, n = None, None, 0
    for img in images:
        n += 1
        det = detect(img, config)
        hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
        for rng in config.colours:
            blobs = det.blobs.get(rng.name, [])
            counts[rng.name].append(len(blobs))
            for b in blobs:
                areas[rng.name].append(b.area)
                pix[rng.name].append(_pixels(hsv, rng, b.u, b.v, b.area))
        last, last_det = img, det
    out = []
    for rng in config.colours:
        name = rng.name
        p = np.concatenate(pix[name]) if pix[name] else np.zeros((0, 3), np.uint8)
        found = int(np.median(counts[name])) if counts[name] else 0
        a = np.asarray(areas[name]) if areas[name] else np.zeros(1)
        if len(p):
            h = _unwrap(p[:, 0].astype(int), rng)
            s, v = p[:, 1].astype(int), p[:, 2].astype(int)
            hq = (int(np.percentile(h, 5)) % 180, int(np.percentile(h, 95)) % 180)
            sq, vq = (
                (int(np.percentile(s, 5)), int(np.percentile(s, 95))),
                (int(np.percentile(v, 5)), int(np.percentile(v, 95))),
            )
            sug = _suggest(h, s, v, rng)
        else:
            hq, sq, vq, sug = (0, 0), (0, 0), (0, 0), {}
        out.append(
            ColourCheck(
                name,
                int(expected.get(name, 0)),
                found,
                (float(a.min()), float(np.median(a)), float(a.max())),
                hq,
                sq,
                vq,
                sq[0] - rng.sat[0],
                vq[0] - rng.val[0],
                sug,
            )
        )
    return out, last, last_det, n


def annotate(img: NDArray[np.uint8], det: Detections, path: Path) -> None:
    """``img`` with each detection circled and numbered, written to ``path``."""
    out = img.copy()
    colours = {"red": (255, 255, 0), "green": (255, 0, 255)}
    for name, blobs in det.blobs.items():
        for i, b in enumerate(blobs):
            r = int(max(3, np.sqrt(b.area / np.pi) + 3))
            c = colours.get(name, (255, 255, 255))
            cv2.circle(out, (int(round(b.u)), int(round(b.v))), r, c, 1, cv2.LINE_AA)
            cv2.putText(out, f"{name[0]}{i}", (int(b.u) + r, int(b.v) - r), cv2.FONT_HERSHEY_SIMPLEX, 0.4, c, 1)
    if not cv2.imwrite(str(path), out):
        raise OSError(f"cannot write {path}")
