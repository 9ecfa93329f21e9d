"""The ``viscut`` command.

Exit codes (docs/design.md): 0 success, 2 bad input (one line per problem naming the
field and the reason, no traceback), 1 the run itself failed (whatever was recorded so far
is kept).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import textwrap
import warnings
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from viscut import __version__
from viscut.scenario import (
    feature_marker_count,
    PRESETS,
    Scenario,
    ScenarioError,
    apply_overrides,
    apply_preset,
    default_scenario,
    dumps_scenario,
    load_scenario,
    parse_set,
    scenario_reference,
    scenario_sha256,
)
from viscut.errors import RunFailed, not_a_file
from viscut.report import flatten
from viscut.runner import duration_problem, run_to_folder

__all__ = ["main", "BadInput", "RunFailed"]


class BadInput(Exception):
    """Bad command-line input: exit code 2 with this one-line message."""


SCENARIO_HELP = (
    "A scenario is a TOML file with these tables (all optional; missing keys take the defaults\n"
    "of the built-in scenario, which `viscut scenario show` prints in full). SI units.\n\n"
    + scenario_reference()
    + "\nPresets (--preset NAME, applied over the scenario):\n"
    + "\n".join(
        textwrap.fill(
            "; ".join(f"{p} = {v}" for p, v in flatten(d).items()),
            95,
            initial_indent=f"  {k:<8} ",
            subsequent_indent=" " * 11,
        )
        for k, d in PRESETS.items()
    )
)


def _resolve_scenario(args: argparse.Namespace) -> Scenario:
    files = args.scenario or []
    if isinstance(files, str):
        files = [files]
    scen = load_scenario(files[0]) if files else default_scenario()
    for f in files[1:]:  # later files merge over earlier ones (e.g. a calib.toml fragment)
        scen = apply_overrides(scen, _toml_fragment(f))
    over: dict[str, Any] = {}
    if getattr(args, "preset", None):
        scen = apply_preset(scen, args.preset)
    if getattr(args, "set", None):
        over = parse_set(args.set)
    if getattr(args, "seed", None) is not None:
        over["seed"] = args.seed
    return apply_overrides(scen, over) if over else scen


def _toml_fragment(path: str) -> dict[str, Any]:
    import tomllib

    p = Path(path)
    if not p.is_file():
        raise ScenarioError([f"{p}: " + not_a_file(p)])
    try:
        return tomllib.loads(p.read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ScenarioError([f"{p}: <toml>: {exc}"]) from None


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scenario",
        metavar="FILE",
        action="append",
        help="scenario TOML file (default: built-in); repeat to merge fragments over it in order",
    )
    p.add_argument("--preset", metavar="NAME", help=f"preset over the scenario: {', '.join(PRESETS)}")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument(
        "--set",
        action="append",
        metavar="KEY=VALUE",
        help="override a field by its dotted path, e.g. --set camera.fx=800 (repeatable)",
    )


def cmd_scenario_show(args: argparse.Namespace) -> int:
    sys.stdout.write(dumps_scenario(_resolve_scenario(args)))
    return 0


def cmd_scenario_validate(args: argparse.Namespace) -> int:
    files = list(args.file or []) + list(args.scenario or [])
    args.scenario = files or None
    preflight(_resolve_scenario(args))
    what = " + ".join(files) if files else "the built-in scenario"
    extra = (["--preset " + args.preset] if args.preset else []) + [f"--set {x}" for x in args.set or []]
    print(f"{' '.join([what] + extra)}: ok")
    return 0


#: the header of ``viscut scenario rig``'s template
RIG_HEADER = """\
# A rig's scenario. On a real arm the simulated truth means nothing: the controller takes
# what it believes from [belief] (the camera as placed and measured, the knife's mount as
# built), refined by the calibration motion (calibration.mode = "online") or replaced by
# what `viscut calibrate` writes (--calibration FILE; mode "given" then).
# Fill in: [belief.camera] (intrinsics from the datasheet or a checkerboard, the camera's
# position and the point it looks at, in the robot base frame, m), [belief.knife.mount]
# (the knife frame on the flange), [object] and [path] (what you cut), [robot].
# Then: viscut camera --camera 0 --scenario rig.toml      (the markers seen?)
#       viscut cut --robot ur_rtde:HOST --camera 0 --scenario rig.toml --dry-run
"""


def rig_template(scen: Scenario) -> str:
    """A rig's scenario from ``scen``: its design, ``[belief]`` tables holding what it believes
    (for the built-in scenario, the lab's camera and mount), no simulated calibration errors."""
    from viscut.recording import belief_tables, pose_table
    from viscut.sim.belief import scenario_calibration
    from viscut.scenario import to_dict

    d = to_dict(scen)
    d["calibration"] = {**PRESETS["exact"]["calibration"], "mode": "online"}
    # without simulated errors the belief is the scenario's own camera and mount (or its [belief])
    _, belief = scenario_calibration(apply_overrides(scen, {"calibration": d["calibration"]}))
    d["belief"] = belief_tables(belief.camera, belief.T_flange_knife)
    d["belief"]["object"] = {"pose": pose_table(belief.T_world_obj)}
    if d.get("name") == "default":
        d["name"] = "rig"
    return RIG_HEADER + dumps_scenario(apply_overrides(default_scenario(), d))


def cmd_scenario_rig(args: argparse.Namespace) -> int:
    sys.stdout.write(rig_template(_resolve_scenario(args)))
    return 0


def preflight(scen) -> None:
    """The checks ``viscut run`` makes before it simulates (the schema's, and the preflight's
    on the built model: mesh size, the camera's view, joint speeds, reach), raising
    ScenarioError; ``validate``, ``ablate`` and ``sweep`` make the same ones. An error of
    another kind while building is left for the run to report in its folder."""
    from viscut.sim import build_world

    try:
        build_world(scen)
    except ScenarioError:
        raise
    except Exception:
        pass


def _check_creatable(out: Path, name: str) -> None:
    """``out`` can be created and written: its nearest existing ancestor is a folder this
    process may write in (checked before any work, so that nothing is computed for an output
    that cannot be written)."""
    if out.exists():
        if not os.access(out, os.W_OK):
            raise BadInput(f"{name}: {out} is not writable")
        return
    parent = out.parent
    while not parent.exists():
        if parent.parent == parent:
            break
        parent = parent.parent
    if parent.exists() and not parent.is_dir():
        raise BadInput(f"{name}: {out}: {parent} is a file, not a folder")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise BadInput(f"{name}: {out}: {parent} is not writable")


def _check_out_file(out: Path, force: bool) -> None:
    """An output file is not overwritten without ``--force`` (checked before any work)."""
    if out.is_dir():
        raise BadInput(f"--out: {out} is a folder, not a file")
    if out.exists() and not force:
        raise BadInput(f"--out: {out} exists (use --force to overwrite)")
    _check_creatable(out, "--out")
    if not out.exists():  # created and removed again: the one test a file system answers surely
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.open("a").close()
            out.unlink()
        except OSError as e:
            raise BadInput(f"--out: {out}: {e.strerror or e}") from None
    elif not os.access(out, os.W_OK):
        raise BadInput(f"--out: {out} is not writable")


def _write_text(out: Path, text: str) -> None:
    """Write an output file checked by :func:`_check_out_file`; one line if it fails still."""
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text, encoding="utf-8")
    except OSError as e:
        raise BadInput(f"--out: {out}: {e.strerror or e}") from None


#: files by which a folder is known to hold viscut output (``--force`` empties only such a folder)
_OUTPUT_MARKS = ("metrics.json", "scenario.toml", "ablation.json", "frames.csv", "results.parquet")


def _check_out(out: Path, force: bool, name: str = "--out") -> None:
    """An output folder: absent, empty, or (with ``--force``) one that holds viscut output.
    Nothing is created or removed here: every check of a command runs before it writes."""
    if out.exists() and not out.is_dir():
        raise BadInput(f"{name}: {out} exists and is not a folder")
    _check_creatable(out, name)
    if out.is_dir() and any(out.iterdir()):
        if not force:
            raise BadInput(f"{name}: {out} is not empty (use --force to overwrite)")
        if not any((out / f).exists() for f in _OUTPUT_MARKS):
            raise BadInput(
                f"{name}: {out} is not empty and holds no viscut output; --force empties only a folder viscut wrote"
            )


def _prepare_out(out: Path, force: bool) -> None:
    """Create the (checked) output folder; with ``force``, empty it first, so that it holds
    this run's files only."""
    import shutil

    try:
        if force and out.is_dir():
            for p in out.iterdir():
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p)
                else:
                    p.unlink()
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise BadInput(f"--out: {out}: {e.strerror or e}") from None


def _check_duration(duration: float | None, scen) -> None:
    if duration is not None and (why := duration_problem(duration, scen)) is not None:
        raise BadInput(f"--duration: {why}")


def cmd_run(args: argparse.Namespace) -> int:
    from viscut.errors import interrupt

    with interrupt.installed():  # from here on, Ctrl-C ends the run as stopped: interrupted
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    from viscut import report

    scen = _resolve_scenario(args)
    out = Path(args.out) if args.out else Path("runs") / scen.name
    _check_out(out, args.force)
    if args.rerun:
        import importlib.util

        if importlib.util.find_spec("rerun") is None:
            raise BadInput("--rerun: the rerun-sdk is not installed (pip install 'viscut[rerun]')")
    record = Path(args.record) if args.record else None
    if record is not None:
        if record.resolve() == out.resolve():
            raise BadInput("--record: must be another folder than --out")
        _check_out(record, args.force, "--record")
    _check_duration(args.duration, scen)
    if scen.fault is not None:
        raise BadInput("fault: faults are injected on viscut cut's real-time runner; viscut run injects none")
    from viscut.sim.frame_path import check_mode

    try:
        check_mode(args.frame_path)
    except ValueError as e:
        raise BadInput(f"--frame-path: {e}") from None
    preflight(scen)
    # every check passed: now the folders are written
    _prepare_out(out, args.force)
    if record is not None:
        _prepare_out(record, args.force)
    m = run_to_folder(
        scen,
        out,
        video=not args.no_video,
        progress=True,
        rerun_path=args.rerun,
        duration=args.duration,
        record=record,
        frame_path=args.frame_path,
        raw_video=args.raw_video,
        plots=not args.no_plots,
    )
    print(f"run folder: {out}")
    if record is not None:
        print(f"recording: {record}")
    print(report.summary_table(m))
    _print_warnings(m)
    files = sorted(p.name for p in out.iterdir())
    print("files: " + ", ".join(files) + (f", {args.rerun}" if args.rerun else ""))
    if m["status"] != "completed":
        raise RunFailed(f"{m['status']} (what was recorded is in {out})")
    return 0


def _print_warnings(m: dict[str, Any]) -> None:
    """A run's warnings (metrics.json's ``warnings``), one line each on stderr."""
    for w in m.get("warnings") or []:
        print(f"warning: {w}", file=sys.stderr)


def cmd_cut(args: argparse.Namespace) -> int:
    from viscut.errors import interrupt

    with interrupt.installed():  # from here on, Ctrl-C stops the arm and ends the cut
        return _cut(args)


def _cut(args: argparse.Namespace) -> int:
    from viscut import report
    from viscut.sim import realtime

    try:
        kind, host = realtime.parse_robot(args.robot)
    except ValueError as e:
        raise BadInput(str(e)) from None
    cam = args.camera
    if kind == "sim" and cam != "sim":
        raise BadInput(f"--camera: {cam!r}: the simulated arm is seen only by the simulated camera (--camera sim)")
    if kind != "sim" and cam == "sim":
        raise BadInput(
            "--camera: a real arm needs a real camera: a device index, a stream URL, a video file or recording:DIR"
        )
    if (
        kind != "sim"
        and not cam.isdigit()
        and "://" not in cam
        and not cam.startswith("recording:")
        and not Path(cam).is_file()
    ):
        raise BadInput(f"--camera: {cam}: " + not_a_file(cam, "a video"))
    scen = _cut_scenario(args)
    if kind != "sim":
        _check_rig_belief(scen, args)
        if scen.fault is not None:
            raise BadInput("fault: faults are injected on the simulated rig only (--robot sim), never on an arm")
    _check_duration(args.duration, scen)
    preflight(scen)
    if args.recording:
        scen = _calibrated_from(scen, Path(args.recording))
    if args.dry_run:
        q_now = _joints_now(kind, host, scen)
        print(_calibration_line(scen, args))
        print(realtime.dry_run_report(scen, q_now))
        _dry_run_camera(scen, cam)
        print("dry run: nothing was moved")
        return 0
    out = Path(args.out) if args.out else Path("runs") / f"{scen.name}-cut"
    _check_out(out, args.force)
    record = Path(args.record) if args.record else None
    if record is not None:
        if record.resolve() == out.resolve():
            raise BadInput("--record: must be another folder than --out")
        _check_out(record, args.force, "--record")
    _prepare_out(out, args.force)
    if record is not None:
        _prepare_out(record, args.force)
    try:
        from viscut.runner import _recording_scenario

        rec_spec = None if record is None else (record, _recording_scenario(scen))
        m = realtime.cut_to_folder(scen, out, args.robot, cam, duration=args.duration, record=rec_spec)
    except RuntimeError as e:  # no connection to the arm, a backend refusing a mode
        if isinstance(e, RunFailed):
            raise
        raise RunFailed(str(e)) from None
    print(f"run folder: {out}")
    if record is not None:
        print(f"recording: {record}")
    print(report.summary_table(m))
    _print_warnings(m)
    rt = m["realtime"]
    j = rt["jitter_ms"]
    print(
        f"  control: {rt['control_steps']} periods of {rt['period_s'] * 1e3:g} ms, jitter p50 / p99 / max "
        f"{j['p50']} / {j['p99']} / {j['max']} ms, deadlines missed {rt['deadline_misses']} "
        f"({rt['deadline_miss_pct']} %), frames {rt['frames']} ({rt['frames_dropped']} dropped)"
    )
    if m["status"] != "completed":
        raise RunFailed(f"{m['status']} (what was recorded is in {out})")
    return 0


def _mentions_mode(args: argparse.Namespace) -> bool:
    """Whether the scenario files or ``--set`` say which calibration mode to use."""
    if any(x.split("=", 1)[0].strip() in ("calibration.mode", "calibration") for x in args.set or []):
        return True
    for f in args.scenario or []:
        if "mode" in _toml_fragment(f).get("calibration", {}):
            return True
    return False


def _cut_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario ``viscut cut`` runs: a ``--calibration`` fragment merged last, believed as
    it is (mode ``given``) unless the files or ``--set`` name the mode."""
    if not args.calibration:
        return _resolve_scenario(args)
    frag = _toml_fragment(args.calibration)
    if "belief" not in frag:
        raise BadInput(
            f"--calibration: {args.calibration} has no [belief] table: give the fragment viscut calibrate wrote"
        )
    told = _mentions_mode(args)
    args.scenario = (args.scenario or []) + [args.calibration]
    scen = _resolve_scenario(args)
    return scen if told else apply_overrides(scen, {"calibration": {"mode": "given"}})


def _check_rig_belief(scen: Scenario, args: argparse.Namespace) -> None:
    """On a real arm the simulated truth and its errors mean nothing: the camera and the knife
    mount must be believed as measured ([belief], from viscut scenario rig or viscut
    calibrate)."""
    b = scen.belief
    missing = [n for n, v in (("camera", b and b.camera), ("knife.mount", b and b.knife)) if not v]
    if missing:
        raise BadInput(
            f"--scenario: a real arm needs belief.{' and belief.'.join(missing)}: the scenario's "
            "camera and mount are a simulation's truth with its calibration errors; start the rig's "
            "file from `viscut scenario rig`, or give --calibration FILE (viscut calibrate)"
        )


def _calibration_line(scen: Scenario, args: argparse.Namespace) -> str:
    """What the dry run says of the calibration the controller will use."""
    mode = scen.calibration.mode
    src = f" from {args.calibration}" if args.calibration else (" from [belief]" if scen.belief else "")
    if mode == "given":
        return f"calibration: given{src} (believed as it is; no calibration motion)"
    k = scen.calibration
    return (
        f"calibration: online{src} (a calibration motion of {k.excitation:g} s when the knife markers "
        f"miss their belief by more than {k.excite_above_px:g} px)"
    )


def _dry_run_camera(scen: Scenario, cam: str) -> None:
    """The dry run opens the camera and says what the detector finds in a few frames."""
    from viscut.camera_check import check_frames, frames_of

    expected = {"red": feature_marker_count(scen), "green": 3}
    images = [_first_frame_image(scen)] if cam == "sim" else frames_of(cam, 5)
    try:
        checks, last, _, n = check_frames(images, _detector(scen), expected)
    except ValueError as e:  # the camera cannot be opened: BadSource
        print(f"camera: {e}")
        return
    if n == 0 or last is None:
        print(f"camera {cam}: no frame")
        return
    found = ", ".join(f"{c.name} {c.found} of {c.expected}" for c in checks)
    print(f"camera {cam}: {n} frame(s) {last.shape[1]}x{last.shape[0]} px, markers found: {found}")


def _joints_now(kind: str, host: str | None, scen) -> Any:
    """The arm's joints as read now (a real arm), or the scenario's start (the simulated one)."""
    if kind == "sim":
        from viscut.sim import build_world

        return build_world(scen).q0
    from viscut.io.ur import connect_receive

    import numpy as np

    try:
        rcv = connect_receive(str(host))  # read only: a dry run takes no control of the arm
    except RuntimeError as e:
        raise RunFailed(str(e)) from None
    return np.asarray(rcv.getActualQ(), float)


def _calibrated_from(scen, folder: Path):
    """The scenario with the camera and knife mount calibrated from a recording."""
    import tomllib

    from viscut.controller.calib import CalibrationError
    from viscut.recording import BadRecording, calibrate_recording, calibration_toml
    from viscut.sim.belief import scenario_calibration
    from viscut.sim import build_world

    _, belief = scenario_calibration(scen)
    arm = build_world(scen).controller_setup.arm
    try:
        cal = calibrate_recording(folder, arm, belief.camera, scen.calibration.lens_sd, _detector(scen))
    except BadRecording as e:
        raise BadInput(f"--recording: {e}") from None
    except CalibrationError as e:
        raise RunFailed(f"--recording: calibration failed: {e}") from None
    text = calibration_toml(cal, belief.camera)
    print(text.splitlines()[0])
    over = tomllib.loads(text)
    over["calibration"] = {"mode": "given"}
    return apply_overrides(scen, over)


def _detector(scen: Scenario):
    """The marker detector with the scenario's ``[vision]`` colours."""
    from viscut.controller.vision.markers import DetectorConfig
    from viscut.sim.world import marker_colours

    return DetectorConfig(colours=marker_colours(scen))


def _read_image(path: str):
    import cv2

    p = Path(path)
    if not p.is_file():
        raise BadInput(f"IMAGE: {path}: " + not_a_file(path, "an image"))
    img = cv2.imread(str(p), cv2.IMREAD_COLOR)
    if img is None:
        raise BadInput(f"IMAGE: {path}: not a readable image")
    return img


def cmd_detect(args: argparse.Namespace) -> int:
    from viscut.controller.vision.markers import detect

    d = detect(_read_image(args.image))
    if args.json:
        print(json.dumps({"red": d.as_dict().get("red", []), "green": d.as_dict().get("green", [])}))
        return 0
    for col in ("red", "green"):
        blobs = d.blobs.get(col, [])
        rej = d.rejected.get(col, {})
        print(
            f"{col}: {len(blobs)} found (rejected: {rej.get('area', 0)} by area, {rej.get('shape', 0)} by shape, "
            f"{rej.get('size', 0)} by size against the others)"
        )
        for i, b in enumerate(blobs):
            print(f"  {i}: u = {b.u:8.2f} px  v = {b.v:8.2f} px  area {b.area:5.0f} px  elongation {b.elongation:.2f}")
    return 0


def cmd_track(args: argparse.Namespace) -> int:
    from viscut.io.video import track_video

    res = track_video(args.video, Path(args.out), n_red=args.red, n_green=args.green, gate=args.gate)
    print(f"{res.frames} frames tracked, written to {args.out}")
    for col in ("red", "green"):
        sh = res.seen.get(col, [])
        print(f"  {col}: {len(sh)} marker(s), seen in " + (", ".join(f"{100 * x:.0f} %" for x in sh) or "no frame"))
    short = res.short_of({"red": args.red, "green": args.green})
    for why in short:
        print(f"warning: {why}", file=sys.stderr)
    if short:
        return 1
    return 0


def cmd_camera(args: argparse.Namespace) -> int:
    from viscut.camera_check import annotate, check_frames, frames_of

    scen = _resolve_scenario(args)
    out = Path(args.out)
    _check_out_file(out, True)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp"):
        raise BadInput(f"--out: {out}: use an image extension (.png, .jpg, ...)")
    if args.frames < 1:
        raise BadInput(f"--frames: must be >= 1, got {args.frames}")
    config = _detector(scen)
    expected = {"red": feature_marker_count(scen), "green": 3}
    if args.camera == "sim":
        images: Any = [_first_frame_image(scen)]
    else:
        images = frames_of(args.camera, args.frames)
    checks, last, det, n = check_frames(images, config, expected)
    if n == 0 or last is None or det is None:
        raise RunFailed(f"--camera: {args.camera}: no frame could be read")
    print(f"{args.camera}: {n} frame(s), {last.shape[1]}x{last.shape[0]} px")
    for c, rng in zip(checks, config.colours):
        print("  " + c.line(rng))
    annotate(last, det, out)
    print(f"annotated frame: {out}")
    sug = {c.name: c.suggested for c in checks if c.suggested}
    if sug:
        from viscut.scenario import dumps_toml

        print("a [vision] table for this light (merge it with --scenario):")
        print("\n".join("  " + x for x in dumps_toml({"vision": sug}).splitlines() if x.strip()))
    short = [c for c in checks if not c.ok]
    for c in short:
        print(f"warning: {c.name}: {c.found} of {c.expected} markers found", file=sys.stderr)
    return 1 if short else 0


def _first_frame_image(scen: Scenario):
    """The simulated camera's first frame of ``scen`` (with its noise)."""
    import numpy as np

    from viscut.plant.render import render
    from viscut.sim import build_world, make_plant_object, scene_view

    w = build_world(scen)
    rng = np.random.default_rng(scen.seed)
    obj = make_plant_object(w, rng)
    obj.settle(None)
    view = scene_view(w, obj.node_pos, w.arm.knife_pose(w.q0))
    return render(w.camera, view, noise_sigma=scen.noise.image_sigma, rng=rng, blur=scen.noise.blur)


def cmd_render(args: argparse.Namespace) -> int:
    import cv2

    scen = _resolve_scenario(args)
    out = Path(args.out)
    if out.suffix.lower() not in (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff"):
        raise BadInput(f"--out: {out}: use an image extension (.png, .jpg, ...)")
    img = _first_frame_image(scen)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), img):
        raise BadInput(f"--out: {out}: could not write the image")
    print(f"first camera frame written to {out}")
    return 0


def cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    _check_out_file(Path(args.out), args.force)

    from viscut.controller.calib import CalibrationError
    from viscut.recording import BadRecording, calibrate_recording, calibration_toml
    from viscut.robot import Arm
    from viscut.sim.belief import scenario_calibration
    from viscut.geometry import make_T, rot_rpy

    rec = Path(args.recording)
    if not rec.is_dir():
        raise BadInput(f"RECORDING: {rec}: not a folder")
    args.scenario = args.scenario or ([str(rec / "scenario.toml")] if (rec / "scenario.toml").is_file() else None)
    scen = _resolve_scenario(args)
    _, belief = scenario_calibration(scen)
    try:
        arm = Arm(
            scen.robot.model,
            belief.T_flange_knife,
            scen.knife.markers,
            scen.robot.flange_frame,
            make_T(rot_rpy(*scen.robot.base.rpy), scen.robot.base.xyz),
        )
    except (FileNotFoundError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    try:
        cal = calibrate_recording(rec, arm, belief.camera, scen.calibration.lens_sd, _detector(scen))
    except BadRecording as exc:
        raise BadInput(str(exc)) from None
    except CalibrationError as exc:
        raise RunFailed(str(exc)) from None
    e = cal.estimate
    obj = None
    if not args.no_object:
        import tomllib

        from viscut.calibrate import measure_object

        # the object's pose through the calibrated camera and mount
        obj = measure_object(apply_overrides(scen, tomllib.loads(calibration_toml(cal, belief.camera))), rec)
    text = calibration_toml(cal, belief.camera, obj)
    out = Path(args.out)
    _write_text(out, text)
    print(f"{cal.frames_used} of {cal.frames_total} frames show two knife markers or more")
    print(f"reprojection error {e.rms_px:.3f} px RMS")
    print(
        f"camera: f = {e.K[0, 0]:.2f} / {e.K[1, 1]:.2f} px, principal point ({e.K[0, 2]:.2f}, {e.K[1, 2]:.2f}) px, "
        f"position {np.array2string(e.T_world_cam[:3, 3], precision=5)} m (sd {e.sd['position'] * 1e3:.2f} mm, "
        f"rotation sd {np.degrees(e.sd['rotation']):.3f} deg)"
    )
    print(f"lens: k1 = {e.dist[0]:.4f} (sd {e.sd['k1']:.4f}), k2 = {e.dist[1]:.4f} (sd {e.sd['k2']:.4f})")
    if obj is not None:
        print(f"object: at {np.array2string(obj[0][:3, 3], precision=5)} m in the base ({obj[1]:.2f} px RMS)")
    elif not args.no_object:
        print("object: its pose could not be measured from the first frames (the scenario's belief stays)")
    print(f"written: {out}")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    import importlib.util

    missing = [m for m in ("ray", "pyarrow") if importlib.util.find_spec(m) is None]
    if missing:
        raise BadInput(f"sweep: {' and '.join(missing)} not installed: pip install 'viscut[sweep]'")
    from viscut.sweep import SweepError, load_sweep, run_sweep

    try:
        sw = load_sweep(args.file)
    except SweepError as exc:
        for prob in exc.problems:
            print(f"sweep error: {prob}", file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        raise BadInput(f"--workers: must be >= 1, got {args.workers}")
    if args.timeout is not None and not args.timeout > 0:
        raise BadInput(f"--timeout: must be > 0, got {args.timeout}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out: {out} exists and is not a folder")
    # every point passes run's checks before any runs (the seed changes no check: one per
    # scenario); of points drawn at random, those the checks refuse (a camera that cannot see
    # the cut) are results, recorded as refused with the reason
    problems, checked, refused = [], set(), 0
    for pt in sw.points:
        key = scenario_sha256(pt.scenario.model_copy(update={"seed": 0}))
        if key in checked:
            continue
        checked.add(key)
        try:
            preflight(pt.scenario)
        except ScenarioError as e:
            if sw.mode == "random":
                refused += 1
                continue
            where = ", ".join(f"{k} = {v}" for k, v in pt.labels.items())
            problems += [f"point {where}: {m}" for m in e.problems]
    if problems:
        for prob in problems:
            print(f"sweep error: {prob}", file=sys.stderr)
        return 2
    out.mkdir(parents=True, exist_ok=True)
    print(f"sweep {sw.name}: {len({p.id for p in sw.points})} points into {out}")
    if refused:
        print(f"  {refused} drawn point(s) refused by the run's checks: recorded as refused, with the reason")
    try:
        rows = run_sweep(
            sw, out, workers=args.workers, address=args.address, timeout=args.timeout, progress=not args.no_progress
        )
    except SweepError as exc:
        for prob in exc.problems:
            print(f"sweep error: {prob}", file=sys.stderr)
        return 2
    bad = sum(r["status"] != "completed" for r in rows)
    print((out / "summary.md").read_text(encoding="utf-8"))
    print(f"written: {out / 'results.parquet'}, {out / 'results.csv'}, {out / 'summary.md'}, {out / 'plots'}")
    return 0 if bad == 0 else 1


def cmd_ablate(args: argparse.Namespace) -> int:
    from viscut.errors import interrupt

    with interrupt.installed():
        return _ablate(args)


def _ablate(args: argparse.Namespace) -> int:
    from viscut.ablate import ablate, variants
    from viscut.scenario import apply_overrides

    scen = _resolve_scenario(args)
    _check_duration(args.duration, scen)
    out = Path(args.out) if args.out else Path("runs") / f"{scen.name}-ablation"
    _check_out(out, args.force)
    for _, _, over in variants(scen):
        preflight(apply_overrides(scen, over) if over else scen)
    _prepare_out(out, args.force)
    rows = ablate(scen, out, duration=args.duration)
    print((out / "ablation.md").read_text(encoding="utf-8"))
    print(f"written: {out / 'ablation.md'}, {out / 'ablation.json'}")
    return 0 if all(r["status"] == "completed" for r in rows) else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="viscut",
        description="Vision-based cutting control of deformable objects (Yang et al., RCAR 2016).",
    )
    ap.add_argument("--version", action="version", version=f"viscut {__version__}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND")

    p = sub.add_parser("run", help="run a scenario in closed loop and write a run folder")
    _add_scenario_args(p)
    p.add_argument("--out", metavar="DIR", help="run folder (default runs/<scenario name>)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty run folder")
    p.add_argument("--no-video", action="store_true", help="do not write camera.mp4")
    p.add_argument(
        "--no-plots", action="store_true", help="do not draw the plots (metrics.json and timeseries.csv only)"
    )
    p.add_argument(
        "--raw-video", action="store_true", help="camera.mp4 as the camera sees it, without the plan drawn on it"
    )
    p.add_argument("--rerun", metavar="FILE.rrd", help="also write a Rerun recording (needs viscut[rerun])")
    p.add_argument(
        "--record", metavar="DIR", help="also write a recording (raw frames, times, joints) for viscut calibrate"
    )
    p.add_argument("--duration", type=float, default=None, help="simulate only the first S seconds")
    p.add_argument(
        "--frame-path",
        choices=["auto", "worker", "inline"],
        default="auto",
        help="where camera frames are rendered and processed: a worker process beside the "
        "loop, or inline (auto: a worker on Linux with 2 or more CPUs, inline when "
        "writing a video); "
        "the same results either way",
    )
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("cut", help="run the controller in real time on a robot and a camera")
    _add_scenario_args(p)
    p.add_argument(
        "--robot",
        default="sim",
        metavar="sim|ur_rtde:HOST",
        help="the arm: the simulated plant in its own process (default), or a UR arm through ur_rtde",
    )
    p.add_argument(
        "--camera",
        default="sim",
        metavar="sim|DEVICE|FILE|URL|recording:DIR",
        help="the camera: the simulated one (with --robot sim), an OpenCV device index, a stream URL, "
        "a video file, or a recording folder",
    )
    p.add_argument(
        "--calibration",
        metavar="FILE",
        help="the fragment viscut calibrate wrote: believed as it is (calibration.mode 'given' unless the "
        "scenario or --set says otherwise)",
    )
    p.add_argument(
        "--from-recording",
        "--recording",
        dest="recording",
        metavar="DIR",
        help="calibrate the camera and knife mount from this recording first (what --record wrote)",
    )
    p.add_argument(
        "--record", metavar="DIR", help="write a recording (frames, capture times, joints), as viscut run --record"
    )
    p.add_argument(
        "--dry-run", action="store_true", help="connect, read, calibrate, plan and print the motion; move nothing"
    )
    p.add_argument("--out", metavar="DIR", help="run folder (default runs/<scenario name>-cut)")
    p.add_argument("--force", action="store_true", help="overwrite a run folder viscut wrote")
    p.add_argument("--duration", type=float, default=None, help="stop after S seconds")
    p.set_defaults(func=cmd_cut)

    p = sub.add_parser("calibrate", help="calibrate the camera and knife mount from a recording")
    p.add_argument("recording", metavar="RECORDING", help="folder written by viscut run --record (or a real rig)")
    p.add_argument("--out", required=True, metavar="calib.toml", help="TOML fragment to merge with --scenario")
    p.add_argument("--force", action="store_true", help="overwrite an existing --out file")
    p.add_argument(
        "--no-object", action="store_true", help="leave the object's pose out (it was moved after the recording)"
    )
    _add_scenario_args(p)
    p.set_defaults(func=cmd_calibrate)

    p = sub.add_parser("camera", help="check that the camera sees the markers, and fit their colours to the light")
    p.add_argument(
        "--camera",
        default="sim",
        metavar="sim|DEVICE|FILE|URL|recording:DIR",
        help="the camera: an OpenCV device index, a stream URL, a video file, a recording, or the simulated one",
    )
    p.add_argument("--frames", type=int, default=30, help="frames to check (default 30)")
    p.add_argument("--out", default="camera-check.png", metavar="IMAGE", help="the annotated frame")
    _add_scenario_args(p)
    p.set_defaults(func=cmd_camera)

    p = sub.add_parser("detect", help="find the red and green markers in an image")
    p.add_argument("image", metavar="IMAGE")
    p.add_argument("--json", action="store_true", help='print {"red": [[u, v], ...], "green": [...]}')
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("track", help="track markers through a video (file or camera index)")
    p.add_argument("video", metavar="VIDEO", help="a video file, a camera index, or recording:DIR")
    p.add_argument("--out", required=True, metavar="tracks.csv")
    p.add_argument("--red", type=int, default=None, help="number of red markers (default: as in the first frame)")
    p.add_argument("--green", type=int, default=None, help="number of green markers (default: as in the first frame)")
    p.add_argument("--gate", type=float, default=15.0, help="largest jump of a marker between frames (px)")
    p.set_defaults(func=cmd_track)

    p = sub.add_parser("render", help="render the first camera frame of a scenario")
    _add_scenario_args(p)
    p.add_argument("--out", required=True, metavar="IMAGE")
    p.set_defaults(func=cmd_render)

    p = sub.add_parser("sweep", help="run a robustness study (a sweep file) on Ray, resumable")
    p.add_argument("file", metavar="FILE", help="sweep TOML file (see viscut.sweep)")
    p.add_argument(
        "--out", required=True, metavar="DIR", help="sweep folder: points/, results.parquet/.csv, summary.md, plots/"
    )
    p.add_argument("--workers", type=int, default=None, help="local Ray workers (default: the cores)")
    p.add_argument("--address", default=None, help="join an existing Ray cluster instead (e.g. auto, host:6379)")
    p.add_argument("--timeout", type=float, default=None, help="seconds per point before it is killed")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("ablate", help="run the method's variants on one scenario and tabulate them")
    _add_scenario_args(p)
    p.add_argument("--out", metavar="DIR", help="folder for ablation.md/json (default runs/<name>-ablation)")
    p.add_argument("--force", action="store_true", help="overwrite a non-empty folder")
    p.add_argument("--duration", type=float, default=None, help="simulate only the first N seconds")
    p.set_defaults(func=cmd_ablate)

    p = sub.add_parser(
        "scenario",
        help="show or validate scenarios",
        description=SCENARIO_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ssub = p.add_subparsers(dest="scommand", metavar="ACTION", required=True)
    ps = ssub.add_parser("show", help="print the resolved scenario as TOML")
    _add_scenario_args(ps)
    ps.set_defaults(func=cmd_scenario_show)
    pv = ssub.add_parser("validate", help="check scenario files merged in order, as run takes them")
    pv.add_argument("file", metavar="FILE", nargs="*", help="scenario files (and fragments) merged in order")
    _add_scenario_args(pv)
    pv.set_defaults(func=cmd_scenario_validate)
    pr = ssub.add_parser("rig", help="print a template scenario for a real arm and camera")
    _add_scenario_args(pr)
    pr.set_defaults(func=cmd_scenario_rig)

    from viscut import bench

    bench.register(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``viscut`` command; returns the exit code."""
    # OpenCV's FFmpeg backend logs its decoding errors to stderr itself ("[png @ 0x...] Invalid
    # PNG signature" before viscut's own one-line error); a user's setting is kept
    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")
    os.environ.setdefault("OPENCV_LOG_LEVEL", "ERROR")  # and OpenCV's "[ WARN:0] ... imread_(...)"
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        # numpy's floating-point warnings are not for a command's user: odd values (a 1e300
        # coordinate, a 5e-324 stiffness) overflowed in the checks that refuse them and printed
        # warnings before the one-line error; results are checked for finiteness where it matters
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            code = int(args.func(args) or 0)
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
            return code
    except BrokenPipeError:
        # the reader went away (``viscut detect img.png | head -3``): nothing more to say; the
        # rest of the output goes nowhere, without the interpreter's traceback at exit
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except ScenarioError as exc:
        for prob in exc.problems:
            print(f"scenario error: {prob}", file=sys.stderr)
        return 2
    except BadInput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # BadSource and other input errors raised below the CLI
        from viscut.errors import MissingExtra
        from viscut.io.video import BadSource

        if isinstance(exc, (BadSource, MissingExtra)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise
    except RunFailed as exc:
        msg = str(exc)
        if msg.startswith("stopped: "):  # a stop is not a failure, and the console says which
            print(f"run stopped: {msg[len('stopped: ') :]}", file=sys.stderr)
        else:
            print(f"run failed: {msg}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
