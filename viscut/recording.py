"""Recordings: camera frames with their capture times and the joint readings at capture
(docs/design.md), and offline calibration from them (``viscut calibrate``).

A recording is a folder:

* ``frames/000000.png``, ...: the raw camera images (BGR, no overlay), as a real camera
  delivers them (undistorted, if the lens distorts: viscut models no distortion);
* ``frames.csv``: one row per frame, ``frame,t,file,q1,...,qn``: the frame number, the capture
  time (s), the image file relative to the folder and the joint angles (rad) read at capture;
* ``scenario.toml``: the setup as the recorder believed it: the robot, the knife and its
  markers, the believed knife mount and camera (intrinsics and pose) as the starting guess.

``viscut run --record DIR`` writes one from simulation (:class:`RecordingWriter`); a real rig
writes the same files. :func:`calibrate_recording` runs the online mode's estimator
(:func:`~viscut.controller.camera_arm.calibrate_camera_arm`) in batch over every frame that shows all knife
markers and returns a TOML fragment that ``viscut run --scenario`` merges.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from viscut.scenario import dumps_toml
from numpy.typing import NDArray

from viscut.controller.camera_arm import CameraEstimate, calibrate_camera_arm
from viscut.controller.vision.markers import DetectorConfig
from viscut.robot import Arm
from viscut.camera import Camera, project
from viscut.geometry import rpy_of

Array = NDArray[np.float64]

__all__ = ["RecordingWriter", "BadRecording", "calibrate_recording", "belief_tables", "calibration_toml"]


class BadRecording(ValueError):
    """A recording folder that cannot be read; the message names the file and the reason."""


def pose_table(T: Array) -> dict[str, list[float]]:
    """A scenario's pose table (``xyz``, ``rpy``) for the rigid transform ``T``."""
    return {"xyz": [float(v) for v in T[:3, 3]], "rpy": [float(v) for v in rpy_of(T[:3, :3])]}


def belief_tables(camera: Camera, T_flange_knife: Array) -> dict[str, Any]:
    """``[camera]`` and ``[knife.mount]`` tables for a camera and a knife mount."""
    T = camera.T_world_cam
    pos = T[:3, 3]
    K = camera.K
    return {
        "camera": {
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "width": int(camera.width),
            "height": int(camera.height),
            "position": [float(v) for v in pos],
            "look_at": [float(v) for v in pos + 0.5 * T[:3, 2]],
            "up": [float(v) for v in -T[:3, 1]],
            "distortion": [float(v) for v in np.asarray(camera.dist, dtype=float)],
        },
        "knife": {"mount": pose_table(T_flange_knife)},
    }


class RecordingWriter:
    """Writes a recording folder; call it with (t, image, q) per frame, then :meth:`close`."""

    def __init__(self, folder: Path, scenario_toml: str):
        self.folder = Path(folder)
        (self.folder / "frames").mkdir(parents=True, exist_ok=True)
        (self.folder / "scenario.toml").write_text(scenario_toml, encoding="utf-8")
        self._fh = open(self.folder / "frames.csv", "w", newline="", encoding="utf-8")
        self._csv = csv.writer(self._fh)
        self.n = 0

    def __call__(self, t: float, img: NDArray[np.uint8], q: Array) -> None:
        name = f"frames/{self.n:06d}.png"
        if not cv2.imwrite(str(self.folder / name), img):
            raise OSError(f"--record: cannot write {self.folder / name}")
        if self.n == 0:
            self._csv.writerow(["frame", "t", "file"] + [f"q{i + 1}" for i in range(len(q))])
        self._csv.writerow([self.n, f"{t:.6f}", name] + [f"{v:.9f}" for v in q])
        self.n += 1

    def close(self) -> None:
        self._fh.close()


@dataclass(frozen=True)
class RecordingCalibration:
    estimate: CameraEstimate
    frames_used: int
    frames_total: int


def _read_frames(folder: Path) -> tuple[list[str], Array, Array]:
    p = folder / "frames.csv"
    if not p.is_file():
        raise BadRecording(f"{p}: no such file (a recording folder holds frames.csv, frames/ and scenario.toml)")
    files, ts, qs = [], [], []
    try:
        with open(p, newline="", encoding="utf-8") as fh:
            rd = csv.reader(fh)
            head = next(rd, None)
            if (
                not head
                or head[:3] != ["frame", "t", "file"]
                or len(head) < 4
                or head[3:] != [f"q{j + 1}" for j in range(len(head) - 3)]
            ):
                raise BadRecording(f"{p}: header must be frame,t,file,q1,...,qn, got {head}")
            for row in rd:
                i = rd.line_num
                if len(row) != len(head):
                    raise BadRecording(f"{p}: line {i}: {len(row)} fields, expected {len(head)}")
                vals = [float(v) for v in [row[1], *row[3:]]]
                if not np.all(np.isfinite(vals)):
                    raise BadRecording(f"{p}: line {i}: t and the joint values must be finite numbers")
                f = Path(row[2])
                if f.is_absolute() or ".." in f.parts:
                    raise BadRecording(
                        f"{p}: line {i}: {row[2]!r}: a frame's file must be inside the recording "
                        "folder (a relative path without ..)"
                    )
                ts.append(vals[0])
                files.append(row[2])
                qs.append(vals[1:])
    except (ValueError, UnicodeDecodeError) as e:
        if isinstance(e, BadRecording):
            raise
        raise BadRecording(f"{p}: not a frames table ({e})") from None
    if not files:
        raise BadRecording(f"{p}: no frames")
    return files, np.asarray(ts), np.asarray(qs)


def calibrate_recording(
    folder: Path,
    arm: Arm,
    camera: Camera,
    lens_sd: tuple[float, float] = (0.3, 0.3),
    config: DetectorConfig = DetectorConfig(),
) -> RecordingCalibration:
    """Calibrate the camera (and knife mount) from a recording: ``arm`` is the arm with the
    believed mount and marker design, ``camera`` the believed camera (the starting guess).
    The lens's k1 and k2 are estimated with priors of ``lens_sd`` around the belief's (0:
    kept), from the raw detections (``config``: the detector, with the scenario's colours).

    Identities first come from the believed projection aligned on the detections, in the
    frames that show all three markers (two detections fit any assignment, so they cannot
    tell a rough belief's identities). The camera calibrated from those then predicts every
    marker to a pixel or so, and the frames are matched again without alignment, the ones
    showing two markers included, for the final fit. A camera that never shows all three
    starts from the frames with two, aligned."""
    from viscut.controller.vision.markers import detect, match_aligned

    folder = Path(folder)
    files, _, qs = _read_frames(folder)
    if qs.shape[1] != arm.nq:
        raise BadRecording(f"{folder / 'frames.csv'}: {qs.shape[1]} joint columns, the arm has {arm.nq}")
    T_f, dets = [], []
    for f, q in zip(files, qs):
        img = cv2.imread(str(folder / f), cv2.IMREAD_COLOR)
        if img is None:
            raise BadRecording(f"{folder / f}: missing or not an image")
        dets.append(detect(img, config).points("green"))
        T_f.append(arm.flange_pose(q))
    size = (camera.width, camera.height)

    def matched(cam: Camera, arm_: Arm, least: int, aligned: bool) -> Array:
        """(frames, 3, 2) raw detections assigned to the knife markers."""
        M_ = cam.M()
        UV = np.full((len(qs), 3, 2), np.nan)
        for i, (q, det) in enumerate(zip(qs, dets)):
            y = cam.distort(project(M_, arm_.markers(q), on_behind="nan")[0])
            if len(det) < least or not np.all(np.isfinite(y)):
                continue
            # within 0.3 of the markers' smallest image spacing
            gate = 0.3 * np.linalg.norm(y[:, None] - y[None], axis=2)[np.triu_indices(3, 1)].min()
            uv = match_aligned(y, det, gate, align=aligned)
            if int(np.count_nonzero(np.isfinite(uv).all(axis=1))) >= least:
                UV[i] = uv
        return UV

    UV = matched(camera, arm, 3, True)
    if int(np.count_nonzero(np.isfinite(UV).all(axis=(1, 2)))) < 8:
        UV = matched(camera, arm, 2, True)
    Tf = np.array(T_f)
    est = calibrate_camera_arm(
        Tf, arm.markers_knife, UV, camera.K, arm.T_flange_knife, size, dist0=camera.dist, lens_sd=lens_sd
    )
    arm1 = arm.with_mount(est.T_flange_knife) if est.T_flange_knife is not None else arm
    UV = matched(est.camera(camera.width, camera.height), arm1, 2, False)
    # the priors stay centred on the belief (the mount's and the lens's), not on the first pass
    est = calibrate_camera_arm(
        Tf, arm.markers_knife, UV, est.K, arm.T_flange_knife, size, dist0=camera.dist, lens_sd=lens_sd
    )
    seen = np.asarray(np.isfinite(UV).all(axis=2))
    return RecordingCalibration(est, int(np.count_nonzero(np.any(seen, axis=1))), len(files))


def calibration_toml(cal: RecordingCalibration, camera: Camera, object_pose: tuple[Array, float] | None = None) -> str:
    """The TOML fragment ``[belief.camera]``, ``[belief.knife.mount]`` and, when measured
    (``object_pose``: T_world_obj and its markers' RMS reprojection, px),
    ``[belief.object.pose]``: what the controller then believes, whatever the scenario it is
    merged over, with the figures as comments."""
    e = cal.estimate
    cam = e.camera(camera.width, camera.height)
    tables = belief_tables(cam, e.T_flange_knife if e.T_flange_knife is not None else np.eye(4))
    if e.T_flange_knife is None:
        tables.pop("knife")
    obj_line = "# object pose: not measured (the scenario's belief stays)\n"
    if object_pose is not None:
        T, rms = object_pose
        tables["object"] = {"pose": pose_table(T)}
        obj_line = (
            f"# object pose: from the first frames, the object at rest ({rms:.2f} px RMS); "
            "remove [belief.object] if the object was moved since\n"
        )
    tables = {"belief": tables}
    sd = e.sd
    head = (
        f"# viscut calibrate: {cal.frames_used} of {cal.frames_total} frames, reprojection {e.rms_px:.3f} px RMS\n"
        f"# sd: camera position {sd['position'] * 1e3:.2f} mm, rotation {np.degrees(sd['rotation']):.3f} deg, "
        f"focal {sd['focal'] * 100:.3f} %, principal point {sd['principal']:.2f} px, "
        f"knife mount {sd['mount_position'] * 1e3:.2f} mm / {np.degrees(sd['mount_rotation']):.3f} deg, "
        f"lens k1 {e.dist[0]:.4f} (sd {sd['k1']:.4f}), k2 {e.dist[1]:.4f} (sd {sd['k2']:.4f})\n"
        + obj_line
        + "# the controller believes these values over any scenario: viscut run --scenario SETUP.toml "
        "--scenario THIS.toml --set calibration.mode='\"given\"' (or online, starting from them)\n"
    )
    return head + dumps_toml(tables)
