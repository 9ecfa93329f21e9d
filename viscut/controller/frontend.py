"""The marker front end: detect the coloured markers in a frame, give them their identities,
and drop those whose centroids the scene biases.

Once the markers are being tracked, detection looks only in windows around where they are
predicted (:meth:`MarkerFrontEnd.find`): a window reaches the tracker's gate plus a marker's
diameter beyond the prediction, so it finds every blob the trackers could accept from the whole
frame, with the same centroid; the whole frame is searched at the first frame, before the
object's pose is known, and whenever a blob reaches a window's edge. Before any marker was
seen, or while a rough calibration is refined, the predictions are aligned on the detections by
a 2D similarity first (:func:`~viscut.controller.vision.markers.align_predictions`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from viscut.camera import Camera
from viscut.controller.belief import Belief
from viscut.controller.vision.markers import (
    Detections,
    DetectorConfig,
    Tracker,
    align_predictions,
    detect,
    detector_for,
    disc_shapes,
    overlapping,
)

Array = NDArray[np.float64]

__all__ = ["MarkerFrontEnd", "small_detector"]

#: px: how far a rough calibration's aligned knife-marker prediction may lie from the
#: marker's track for windowed detection to stand for the whole frame
ALIGN_SLACK_PX = 12.0


def small_detector(
    belief: Belief, feat_rest: Array, r_feat: float, base: DetectorConfig = DetectorConfig()
) -> DetectorConfig:
    """The detector for the smallest feature-marker image the believed geometry expects: the
    discs on the top seen at their angle (:func:`~viscut.controller.vision.markers.detector_for`);
    ``base`` where its opening keeps them."""
    T_co = belief.T_cam_obj
    f_cam = feat_rest @ T_co[:3, :3].T + T_co[:3, 3]
    if not np.all(f_cam[:, 2] > 1e-6):
        return base
    S = disc_shapes(belief.camera.K, f_cam, np.tile(T_co[:3, 2], (len(f_cam), 1)), r_feat)
    lam = np.linalg.eigvalsh(S)  # the squared semi-axes, ascending
    minor = np.sqrt(np.maximum(lam[:, 0], 0.0))
    area = np.pi * minor * np.sqrt(lam[:, 1])
    return detector_for(float(minor.min()), float(area.min()), "red", base)


class MarkerFrontEnd:
    """Detection and identity tracking of the 3 knife (green) and ``n_feat`` feature (red)
    markers; ``hidden_frames`` counts the frames in which some marker was dropped as hidden."""

    def __init__(self, n_feat: int, base: DetectorConfig = DetectorConfig()):
        self.base = base  # the detector for the scenario's colours
        self.detector = base
        #: whether the run detects with the detector made for small feature markers
        self.small_markers = False
        self.hidden_frames = 0
        self.red = Tracker(n_feat)
        self.green = Tracker(3)

    def set_detector(self, belief: Belief, feat_rest: Array, r_feat: float) -> None:
        """The detector for the current belief (the small-marker one once the run took it)."""
        self.detector = small_detector(belief, feat_rest, r_feat, self.base) if self.small_markers else self.base

    def _detect_near(
        self, img: NDArray[np.uint8], camera: Camera, uv: Array, r_px: Array, slack: Array | float = 0.0
    ) -> Detections | None:
        """Detection in windows around the predicted markers, or None (detect on the whole
        frame) when a prediction is unknown or a blob reaches a window's edge. A window reaches
        the trackers' gate plus the marker's diameter (plus ``slack`` px, per marker, for a
        prediction that may still move by that much) beyond its prediction."""
        if not np.all(np.isfinite(uv)) or not np.all(np.isfinite(r_px)):
            return None
        half = max(self.green.gate, self.red.gate) + 2.0 * r_px + 8.0 + slack
        uv = camera.distort(uv)  # the windows are in the raw image
        det = detect(img, self.detector, np.column_stack([uv - half[:, None], uv + half[:, None]]))
        return None if det.clipped else det

    def find(
        self,
        img: NDArray[np.uint8],
        t: float,
        camera: Camera,
        y_pred: Array,
        f_uv: Array,
        r_px: Array,
        windowed: bool,
        aligned_k: bool,
    ) -> tuple[Detections, Array | None]:
        """The frame's detections, in windows where the predictions allow it (``windowed``:
        the markers are tracked and the object's pose known), and the knife tracks' guess the
        windows were put around (a rough calibration, ``aligned_k``), or None."""
        det = None
        k_guess = None  # windows around the knife markers' tracks instead of their predictions
        if windowed:
            if not aligned_k:
                det = self._detect_near(img, camera, np.vstack([y_pred, f_uv]), r_px)
            elif self.green.visible is not None and self.green.visible.all():
                # a rough calibration: the prediction is aligned on the detections below, so
                # look around where the tracks go (constant velocity), with room for the
                # aligned prediction to differ; checked after the alignment
                k_guess = self.green.predict(t)
                slack = np.concatenate([np.full(3, ALIGN_SLACK_PX), np.zeros(len(f_uv))])
                det = self._detect_near(img, camera, np.vstack([k_guess, f_uv]), r_px, slack)
        if det is None:
            return detect(img, self.detector), None
        return det, k_guess

    @staticmethod
    def points(det: Detections, camera: Camera) -> tuple[Array, Array]:
        """The knife (green) and feature (red) markers' detected centres, undistorted with the
        believed lens: ideal pinhole points, as every equation downstream takes them."""
        return camera.undistort(det.points("green")), camera.undistort(det.points("red"))

    def track(
        self,
        img: NDArray[np.uint8],
        t: float,
        camera: Camera,
        det: Detections,
        k_guess: Array | None,
        y_pred: Array,
        f_uv: Array,
        aligned_k: bool,
        aligned_f: bool,
    ) -> tuple[Array, NDArray[np.bool_], Array, NDArray[np.bool_], Array, Array]:
        """Identities: the knife markers against ``y_pred``, the feature markers against
        ``f_uv`` (each aligned on the detections first where asked). Returns the tracked
        knife and feature points with their visibility, and the predictions used."""
        kdet, fdet = self.points(det, camera)
        if aligned_k:
            y_al = align_predictions(y_pred, kdet)
            if k_guess is not None and not np.all(np.linalg.norm(y_al - k_guess, axis=1) <= ALIGN_SLACK_PX):
                det = detect(img, self.detector)  # the windows may not hold what the alignment needs
                kdet, fdet = self.points(det, camera)
                y_al = align_predictions(y_pred, kdet)
            y_pred = y_al
        kuv, kvis = self.green.update(t, kdet, y_pred)
        if aligned_f:
            f_uv = align_predictions(f_uv, fdet)
        fuv, fvis = self.red.update(t, fdet, f_uv)
        return kuv, kvis, fuv, fvis, y_pred, f_uv

    def drop_hidden(
        self,
        belief: Belief,
        r_feat: float,
        f_pred: Array,
        uv_pred: Array,
        r_px: Array,
        z: Array,
        kuv: Array,
        kvis: NDArray[np.bool_],
        fuv: Array,
        fvis: NDArray[np.bool_],
    ) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
        """Markers whose predicted discs overlap in the image (the knife seen end-on, a knife
        marker in front of a feature marker) give biased centroids: they are treated as missing
        (NaN in ``kuv``, ``fuv``). A knife marker in front of a feature marker stays measured
        (colours keep them apart); the feature markers are discs on the top: seen at an angle,
        ellipses."""
        T_co = belief.T_cam_obj
        f_cam = f_pred @ T_co[:3, :3].T + T_co[:3, 3]
        shapes = np.full((3 + len(f_pred), 2, 2), np.nan)
        shapes[3:] = disc_shapes(belief.camera.K, f_cam, np.tile(T_co[:3, 2], (len(f_pred), 1)), r_feat)
        hidden = overlapping(uv_pred, r_px, depths=z, colours=np.repeat([0, 1], [3, len(f_pred)]), shapes=shapes)
        kvis = kvis & ~hidden[:3]
        fvis = fvis & ~hidden[3:]
        kuv[~kvis] = np.nan
        fuv[~fvis] = np.nan
        self.hidden_frames += int(hidden.any())
        return kvis, fvis
