"""The ``viscut`` command.

Exit codes (DESIGN.md section 4): 0 success, 2 bad input (one line per problem naming the
field and the reason, no traceback), 1 the run itself failed (whatever was recorded so far
is kept).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

from . import __version__
from .scenario import (
    PRESETS,
    Scenario,
    ScenarioError,
    apply_overrides,
    default_scenario,
    dumps_scenario,
    load_scenario,
    parse_set,
)

__all__ = ["main", "BadInput", "RunFailed"]


class BadInput(Exception):
    """Bad command-line input: exit code 2 with this one-line message."""


class RunFailed(Exception):
    """The run itself failed: exit code 1 with this message."""


SCENARIO_HELP = """\
A scenario is a TOML file with these tables (all optional; missing keys take the defaults
of the built-in scenario, which `viscut scenario show` prints in full). SI units.

  name, seed                 run name, seed of every random generator
  [object]                   size (m, x y z), spacing (m), stiffness (N/m per spring),
                             density (kg/m^3), stiffness_variation, fixed ("bottom"|"none"),
                             fracture_strain, mesh_file (.msh/.vtu, optional)
  [object.pose]              xyz (m), rpy (rad): pose of the object frame in the world
  [object.markers]           layout ("zigzag"|"points"), count, offset (m), points, radius
  [path]                     points [[x, y], ...] on the top face (object frame, m), depth (m),
                             tension (Cardinal spline, 0 = Catmull-Rom), approach, plunge,
                             duration, withdraw (s)
  [camera]                   fx fy cx cy (px), width height (px), position look_at up (m)
  [robot]                    model ("ur3"|"ur5"|"ur10" or a URDF path), q0 (rad), friction
  [robot.base]               xyz, rpy
  [knife]                    length height (m), markers (3 points in the knife frame, m),
                             marker_radius (m)
  [knife.mount]              xyz, rpy: knife frame in the flange frame
  [estimator]                mode ("gradient"|"gradient_paper"|"rls"|"known"|"none"), gamma,
                             gamma_paper, B, theta0, forgetting
  [planner]                  compensate_deformation (bool), predictor_iterations
  [controller]               lambda (1/s), kappa, k2, ki, damping
  [rates]                    physics_hz, control_hz, vision_hz, object_hz
  [noise]                    image_sigma (grey levels), pixel_sigma (px), dropout (0-1),
                             encoder_sigma (rad), blur (px)
Presets: """ + ", ".join(f"{k} ({v})" for k, v in PRESETS.items())


def _resolve_scenario(args: argparse.Namespace) -> Scenario:
    scen = load_scenario(args.scenario) if args.scenario else default_scenario()
    over: dict[str, Any] = {}
    if getattr(args, "preset", None):
        if args.preset not in PRESETS:
            raise ScenarioError([f"--preset: unknown preset {args.preset!r}"])
        scen = apply_overrides(scen, PRESETS[args.preset])
    if getattr(args, "set", None):
        over = parse_set(args.set)
    if getattr(args, "seed", None) is not None:
        over["seed"] = args.seed
    return apply_overrides(scen, over) if over else scen


def _add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scenario", metavar="FILE", help="scenario TOML file (default: built-in)")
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
    load_scenario(args.file)
    print(f"{args.file}: ok")
    return 0


def _prepare_out(out: Path, force: bool) -> None:
    if out.exists() and not out.is_dir():
        raise BadInput(f"--out: {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not force:
        raise BadInput(f"--out: {out} is not empty (use --force to overwrite)")
    out.mkdir(parents=True, exist_ok=True)


def cmd_run(args: argparse.Namespace) -> int:
    scen = _resolve_scenario(args)
    out = Path(args.out) if args.out else Path("runs") / scen.name
    _prepare_out(out, args.force)
    (out / "scenario.toml").write_text(dumps_scenario(scen), encoding="utf-8")
    print(f"scenario resolved and written to {out / 'scenario.toml'}")
    print("the closed loop is not built yet: no simulation was run and no metrics were written")
    return 0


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
    p.set_defaults(func=cmd_run)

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
    pv = ssub.add_parser("validate", help="check a scenario file")
    pv.add_argument("file", metavar="FILE")
    pv.set_defaults(func=cmd_scenario_validate)

    from . import bench

    bench.register(sub)
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``viscut`` command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ScenarioError as exc:
        for prob in exc.problems:
            print(f"scenario error: {prob}", file=sys.stderr)
        return 2
    except BadInput as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"run failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
