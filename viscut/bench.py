"""Benchmarks: ``viscut bench deform|vision|loop [--json]``.

Timings are wall-clock on this machine, best of several repetitions; they are reported, not
asserted (machines are noisy).
"""

from __future__ import annotations

import json
import time
from typing import Any

import numpy as np

__all__ = ["bench_deform", "bench_vision", "bench_loop", "register"]


def _best(fn, reps: int) -> float:
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def _blade_moves(top: float) -> tuple[Any, Any, Any]:
    """The blade, its pose 2 mm deep, and the blade vector 0.1 mm down and 0.1 mm along the
    cut from there (one object update at 10 mm/s and 100 Hz)."""
    from viscut.deform import Blade, blade_vector
    from viscut.geometry import make_T

    blade = Blade(0.06, 0.06)
    T = make_T(np.eye(3), [0.03, 0.0013, top - 0.002])
    T2 = make_T(np.eye(3), [0.0301, 0.0013, top - 0.0021])
    return blade, T, blade_vector(T2, blade)


def _bench_springs(spacings: list[float], rng: np.random.Generator) -> tuple[list[dict], list[dict]]:
    """The warm spring solve after the blade's move, with the two-grid preconditioner and,
    for comparison, the projective-dynamics one."""
    from viscut.deform import EquilibriumSolver, blade_vector, from_mesh
    from viscut.mesh import box_mesh

    equilibrium: list[dict[str, Any]] = []
    compare: list[dict[str, Any]] = []
    for spacing in spacings:
        mesh = box_mesh((0.16, 0.08, 0.04), spacing)
        mod = from_mesh(mesh, 40.0, 0.2, rng)
        blade, T, bv2 = _blade_moves(mesh.top_z)
        for pre in ("twogrid", "pd"):
            solver = EquilibriumSolver(tol=1e-6, preconditioner=pre)
            base = solver.solve(mod, solver.solve(mod, mesh.node_rest.copy()).pos, blade_vector(T, blade)).pos
            res = solver.solve(mod, base, bv2)
            dt = _best(lambda: solver.solve(mod, base, bv2), 5)
            (equilibrium if pre == "twogrid" else compare).append(
                {
                    "nodes": mod.n_nodes,
                    "ms": dt * 1e3,
                    "iterations": res.iterations,
                    "residual": res.residual,
                    "converged": res.converged,
                    "preconditioner": pre,
                }
            )
    return equilibrium, compare


def _bench_sequence(spacings: list[float], rng: np.random.Generator, factor_upto: int, steps: int = 20) -> list[dict]:
    """A cut's sequence of object updates: the blade 0.1 mm further along and (for the first
    10) 0.1 mm deeper at each, each solve warm-started from the last, with the two-grid and
    with a sparse Cholesky factor of the Hessian kept across the steps (``"factor"``; its
    factorisations are inside the time), the latter on meshes up to ``factor_upto`` nodes."""
    from viscut.deform import EquilibriumSolver, blade_vector, from_mesh
    from viscut.geometry import make_T
    from viscut.mesh import box_mesh

    rows: list[dict[str, Any]] = []
    for spacing in spacings:
        mesh = box_mesh((0.16, 0.08, 0.04), spacing)
        mod = from_mesh(mesh, 40.0, 0.2, rng)
        blade, T, _ = _blade_moves(mesh.top_z)
        start = EquilibriumSolver(tol=1e-6)
        base = start.solve(mod, start.solve(mod, mesh.node_rest.copy()).pos, blade_vector(T, blade)).pos
        moves = [
            blade_vector(make_T(np.eye(3), [0.0301 + 1e-4 * k, 0.0013, mesh.top_z - 0.0021 - 1e-4 * min(k, 10)]), blade)
            for k in range(steps)
        ]
        for pre in ("twogrid", "factor") if mod.n_nodes <= factor_upto else ("twogrid",):
            solver = EquilibriumSolver(tol=1e-6, preconditioner=pre)
            solver.solve(mod, base, blade_vector(T, blade))  # the state before the first move
            pos, iters = base, []
            t0 = time.perf_counter()
            for bv in moves:
                r = solver.solve(mod, pos, bv)
                pos = r.pos
                iters.append(r.iterations)
            dt = (time.perf_counter() - t0) / steps
            p = solver.precond
            rows.append(
                {
                    "nodes": mod.n_nodes,
                    "preconditioner": pre,
                    "ms_per_step": dt * 1e3,
                    "iterations_mean": float(np.mean(iters)),
                    "factorisations": int(getattr(p, "factorisations", getattr(p, "coarse_factorisations", 0))),
                    "factor_s": float(getattr(p, "factor_s", 0.0)),
                }
            )
    return rows


def _bench_fem(spacings: list[float], rng: np.random.Generator) -> list[dict]:
    """The FEM plant on the same solve: the example sponge's material."""
    from viscut.deform import EquilibriumSolver, blade_vector
    from viscut.mesh import box_mesh
    from viscut.plant.fem import LinearElasticPreconditioner, fem_from_mesh

    fem = []
    for spacing in spacings:
        mesh = box_mesh((0.16, 0.08, 0.04), spacing, density=6000.0)
        fm = fem_from_mesh(mesh, 2.0e4, 0.3, 100.0, 0.2, rng)
        blade, T, bv2 = _blade_moves(mesh.top_z)
        solver = EquilibriumSolver(tol=1e-6, preconditioner=LinearElasticPreconditioner())
        t_f = time.perf_counter()
        rest = solver.solve(fm, mesh.node_rest.copy()).pos
        factor_s = time.perf_counter() - t_f
        base = solver.solve(fm, rest, blade_vector(T, blade)).pos
        res = solver.solve(fm, base, bv2)
        dt = _best(lambda: solver.solve(fm, base, bv2), 5)
        fem.append(
            {
                "nodes": fm.n_nodes,
                "tets": fm.n_tets,
                "ms": dt * 1e3,
                "iterations": res.iterations,
                "residual": res.residual,
                "converged": res.converged,
                "preconditioner": "linear-elastic",
                "first_solve_with_factorisation_s": factor_s,
            }
        )
    return fem


def bench_deform(quick: bool = False, smoke: bool = False) -> dict[str, Any]:
    """Explicit eq. (1) step at ~1k/10k/100k nodes; warm equilibrium solves at ~1k/10k nodes.
    ``quick``: without the 100k size; ``smoke``: the 1k size only (that the benchmark runs, no
    figure to quote)."""
    from viscut.deform import Blade, EquilibriumSolver, blade_vector, from_mesh
    from viscut.deform import _kernels
    from viscut.deform.model import explicit_step
    from viscut.mesh import box_mesh

    t0 = time.perf_counter()
    m = box_mesh((0.02, 0.02, 0.02), 0.01)
    mod = from_mesh(m, 40.0)
    explicit_step(mod, m.node_rest.copy(), (0.01, 1e-6))
    EquilibriumSolver().solve(mod, m.node_rest.copy(), blade_vector(np.eye(4), Blade(0.01, 0.01)))
    jit_s = time.perf_counter() - t0
    cache_hit = any(
        getattr(k, "stats", None) and k.stats.cache_hits
        for k in (_kernels.spring_delta_sum, _kernels.explicit_step, _kernels.energy_grad)
    )

    rng = np.random.default_rng(0)
    sizes = {"1k": 0.0085, "10k": 0.0039, "100k": 0.0018}
    if quick:
        sizes = {"1k": 0.0085, "10k": 0.0039}
    if smoke:
        sizes = {"1k": 0.0085}
    explicit = []
    for spacing in sizes.values():
        mesh = box_mesh((0.16, 0.08, 0.04), spacing)
        mod = from_mesh(mesh, 40.0, 0.2, rng)
        pos = mesh.node_rest.copy()
        out = np.empty_like(pos)
        work = np.empty_like(pos)
        th = (0.02, 3e-6)
        reps = 200 if mod.n_nodes < 20000 else 30
        dt = _best(lambda: explicit_step(mod, pos, th, out, work), reps)
        explicit.append(
            {
                "nodes": mod.n_nodes,
                "springs": mod.n_springs,
                "ms_per_step": dt * 1e3,
                "springs_per_s": mod.n_springs / dt,
            }
        )

    equilibrium, compare = _bench_springs(list(sizes.values())[:2], rng)
    # the factor at 10k nodes costs about 20 s a factorisation, 70 s in all: not in --quick
    sequence = _bench_sequence(list(sizes.values())[:2], rng, factor_upto=2000 if quick or smoke else 20000)
    fem = _bench_fem(list(sizes.values())[:2], rng)
    return {
        "explicit_step": explicit,
        "equilibrium": equilibrium,
        "equilibrium_pd": compare,
        "equilibrium_sequence": sequence,
        "equilibrium_fem": fem,
        "jit_s": jit_s,
        "jit_from_cache": bool(cache_hit),
    }


def bench_vision(frames: int = 60) -> dict[str, Any]:
    """Render the default scenario's first frame with sigma = 5 grey-level noise, then time
    detection + tracking per frame and measure the centroid error against the true
    projection of every marker centre."""
    from viscut.scenario import default_scenario
    from viscut.sim import build_world, make_plant_object, scene_view
    from viscut.controller.vision.markers import Tracker, detect
    from viscut.plant.render import render

    s = default_scenario()
    w = build_world(s)
    rng = np.random.default_rng(0)
    obj = make_plant_object(w, rng)
    obj.settle(None)
    T_wk = w.arm.knife_pose(w.q0)
    view = scene_view(w, obj.node_pos, T_wk)
    assert view.feature_centres is not None and view.knife_markers is not None
    truth = {"red": w.camera.project(view.feature_centres)[0], "green": w.camera.project(view.knife_markers)[0]}
    imgs = [render(w.camera, view, noise_sigma=5.0, rng=rng) for _ in range(frames)]
    t0 = time.perf_counter()
    render(w.camera, view, noise_sigma=0.0)
    render_ms = (time.perf_counter() - t0) * 1e3
    t0 = time.perf_counter()
    for _ in range(5):
        render(w.camera, view, noise_sigma=5.0, rng=rng)
    render_noise_ms = (time.perf_counter() - t0) / 5 * 1e3
    from viscut.plant.render import NoiseBank

    bank = NoiseBank((w.camera.height, w.camera.width, 3), 5.0, rng)
    t0 = time.perf_counter()
    for _ in range(5):
        render(w.camera, view, rng=rng, noise=bank)
    render_bank_ms = (time.perf_counter() - t0) / 5 * 1e3
    trk = {c: Tracker(len(v)) for c, v in truth.items()}
    for c, tr in trk.items():
        tr.init(truth[c])
    errs, found, total = [], 0, 0
    detect(imgs[0])
    times = []
    for k, img in enumerate(imgs):
        t0 = time.perf_counter()
        d = detect(img)
        out = {c: trk[c].update(k / 30.0, d.points(c), truth[c]) for c in trk}
        times.append(time.perf_counter() - t0)
        for c, (uv, vis) in out.items():
            found += int(vis.sum())
            total += len(vis)
            errs.extend(np.linalg.norm(uv[vis] - truth[c][vis], axis=1))
    # the loop's steady state: windows around the predictions (here the truth), as the
    # controller side's ``_detect_near`` makes them (the gate, a marker's diameter and 8 px)
    allp = np.vstack([truth["red"], truth["green"]])
    f = float(max(w.camera.K[0, 0], w.camera.K[1, 1]))
    zr = w.camera.T_cam_world[2, :3] @ view.feature_centres.T + w.camera.T_cam_world[2, 3]
    zk = w.camera.T_cam_world[2, :3] @ np.asarray(view.knife_markers).T + w.camera.T_cam_world[2, 3]
    half = 15.0 + 2.0 * f * np.concatenate([view.feature_radius / zr, view.knife_radius / zk]) + 8.0
    win = np.column_stack([allp - half[:, None], allp + half[:, None]])
    wtimes = []
    for img in imgs:
        t0 = time.perf_counter()
        detect(img, windows=win)
        wtimes.append(time.perf_counter() - t0)
    e = np.asarray(errs)
    return {
        "ms_per_frame": float(np.median(times) * 1e3),
        "ms_per_frame_best": float(np.min(times) * 1e3),
        "windowed_detect_ms": float(np.median(wtimes) * 1e3),
        "centroid_rms_px": float(np.sqrt(np.mean(e**2))),
        "centroid_max_px": float(e.max()),
        "found_fraction": found / total,
        "frames": frames,
        "noise_sigma": 5.0,
        "render_ms": render_ms,
        "render_with_noise_ms": render_noise_ms,
        "render_with_noise_bank_ms": render_bank_ms,
        "image": [w.camera.width, w.camera.height],
    }


def bench_loop(
    duration: float | None = None, overrides: dict[str, Any] | None = None, frame_path: str = "auto"
) -> dict[str, Any]:
    """The default scenario (with ``overrides``, as ``--set``) in closed loop (no video, no
    plots): realtime factor, CPU seconds per simulated second of each part of the loop
    (:data:`~viscut.sim.loop.CPU_PARTS`; with the frame-path worker, rendering and the
    controller's frame path are the worker's CPU time) and the controller step's wall time
    (p50 / p99 / max, ms); ``frame_wait_s_per_sim_s``: the wall time per simulated second the
    loop spent waiting for the frame-path worker's results (0 inline), the part of the run the
    frame path rather than the loop limits."""
    from viscut.report import metrics
    from viscut.scenario import apply_overrides, default_scenario
    from viscut.sim import simulate

    import numpy as np

    s = default_scenario()
    if overrides:
        s = apply_overrides(s, overrides)
    rec = simulate(s, duration=duration, frame_path=frame_path)
    m = metrics(rec)
    out = dict(m["timing"])
    out["frame_path"] = rec.frame_path
    sim_t = max(rec.sim_time, 1e-9)
    out["cpu_s_per_sim_s"] = {k: round(v / sim_t, 4) for k, v in rec.cpu.items()}
    out["cpu_s_per_sim_s"]["total_timed"] = round(sum(rec.cpu.values()) / sim_t, 4)
    # which side limits the run: wall time the loop spent waiting for the worker's frames (0
    # inline); the rest of the wall time is the loop's own work
    out["frame_wait_s_per_sim_s"] = round(rec.frame_wait_s / sim_t, 4)
    st = np.asarray(rec.control_step_s) * 1e3
    out["control_step_ms"] = (
        {
            "p50": round(float(np.percentile(st, 50)), 4),
            "p99": round(float(np.percentile(st, 99)), 4),
            "max": round(float(st.max()), 4),
        }
        if st.size
        else {}
    )
    out.update(
        {
            "status": m["status"],
            "image_error_rms_last_2s_px": m["image_error_px"]["rms_last_2s"],
            "depth_error_rms_mm": m["cut"]["depth_error_mm"]["rms"],
        }
    )
    return out


def _print_tree(r: dict, indent: str = "  ") -> None:
    """A result dictionary as indented ``key: value`` lines (nested dictionaries as blocks)."""
    for k, v in r.items():
        if isinstance(v, dict):
            print(f"{indent}{k}:")
            _print_tree(v, indent + "  ")
        elif isinstance(v, float):
            print(f"{indent}{k}: {v:.4g}")
        elif isinstance(v, (list, tuple)):
            print(f"{indent}{k}: " + ", ".join(f"{x:.4g}" if isinstance(x, float) else str(x) for x in v))
        else:
            print(f"{indent}{k}: {v}")


def _print_deform(r: dict[str, Any]) -> None:
    print(f"first call (JIT {'cache load' if r['jit_from_cache'] else 'compile'}): {r['jit_s']:.2f} s")
    print("explicit step of eq. (1):")
    for e in r["explicit_step"]:
        print(
            f"  {e['nodes']:>7} nodes {e['springs']:>8} springs  {e['ms_per_step']:8.3f} ms  "
            f"{e['springs_per_s'] / 1e6:6.1f} M springs/s"
        )
    print("warm-started equilibrium after a 0.1 mm down + 0.1 mm forward knife move (tol 1e-6):")
    for e in r["equilibrium"] + r["equilibrium_pd"]:
        print(
            f"  {e['nodes']:>7} nodes  {e['preconditioner']:>8}  {e['ms']:8.1f} ms  {e['iterations']:4d} iterations  "
            f"residual {e['residual']:.1e}  converged {e['converged']}"
        )
    print("a cut's 20 object updates in sequence (0.1 mm along, the first 10 also 0.1 mm down), warm-started:")
    for e in r["equilibrium_sequence"]:
        made = (
            f"  {e['factorisations']} factorisations, the last {e['factor_s']:.2f} s"
            if e["preconditioner"] == "factor"
            else ""
        )
        print(
            f"  {e['nodes']:>7} nodes  {e['preconditioner']:>8}  {e['ms_per_step']:8.1f} ms per update  "
            f"{e['iterations_mean']:4.1f} iterations{made}"
        )
    print("the same on the FEM plant (stable Neo-Hookean, E = 20 kPa, nu = 0.3):")
    for e in r["equilibrium_fem"]:
        print(
            f"  {e['nodes']:>7} nodes {e['tets']:>7} tets  {e['ms']:8.1f} ms  {e['iterations']:4d} iterations  "
            f"residual {e['residual']:.1e}  converged {e['converged']}  "
            f"(first solve with the factorisation {e['first_solve_with_factorisation_s']:.2f} s)"
        )


def register(sub) -> None:
    """Add ``viscut bench`` to the CLI."""
    p = sub.add_parser("bench", help="benchmarks (deform, vision, loop)")
    p.add_argument("what", choices=["deform", "vision", "loop"], help="which benchmark")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--quick", action="store_true", help="deform: skip the largest size; loop: first 2 s only")
    p.add_argument("--smoke", action="store_true", help="deform: the smallest size only (that it runs; no figure)")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="loop: override a scenario field (repeatable), e.g. noise.image_sigma=0",
    )
    p.add_argument(
        "--frame-path",
        choices=["auto", "worker", "inline"],
        default="auto",
        help="loop: camera frames in a worker process or inline (see viscut run --help)",
    )

    def run(args) -> int:
        if args.what == "deform":
            r = bench_deform(quick=args.quick, smoke=args.smoke)
        elif args.what == "vision":
            r = bench_vision()
        else:
            from viscut.scenario import parse_set

            r = bench_loop(
                duration=2.0 if args.quick else None, overrides=parse_set(args.set), frame_path=args.frame_path
            )
        if args.json:
            print(json.dumps(r))
        elif args.what == "deform":
            _print_deform(r)
        else:
            _print_tree(r)
        return 0

    p.set_defaults(func=run)
