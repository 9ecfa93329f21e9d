"""A run says what happened to it: how far it went, whether it was cut short, and an interrupt
recorded as a stop wherever it lands."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import pytest

from viscut.scenario import apply_overrides, default_scenario, parse_set

from conftest import SHORT, load, run_cli, sets


def _short():
    return apply_overrides(default_scenario(), parse_set(list(SHORT)))


@pytest.mark.slow
def test_a_duration_before_the_cut_says_so(tmp_path):
    """--duration ending before the cut: status completed (the run did what was asked), but
    metrics.json's run block says it was cut short, in which phase, and when the cut was due;
    the console says the same. A whole run says it is whole."""
    r = run_cli("run", "--out", str(tmp_path / "d"), "--no-video", "--duration", "1.0", *sets())
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "d")
    run = m["run"]
    assert m["status"] == "completed" and run["cut_short"] == "duration" and run["duration_s"] == 1.0
    assert run["phase_reached"] == "calibrate" and run["ended_s"] == pytest.approx(1.0)
    assert run["cut_start_s"] > 1.0 and run["planned_end_s"] > run["cut_end_s"] > run["cut_start_s"]
    assert not run["cut_made"] and m["cut"]["length_mm"] == 0.0
    assert (
        f"cut short by --duration 1 s at 1.00 s, in the calibrate phase: no cut (the cut was due at "
        f"{run['cut_start_s']:.2f} s" in r.stdout
    )
    # ended during the cut: the cut was not finished
    r = run_cli(
        "run", "--out", str(tmp_path / "c"), "--no-video", "--duration", f"{run['cut_start_s'] + 0.5:.3f}", *sets()
    )
    assert r.returncode == 0, r.stderr
    m = load(tmp_path / "c")
    assert m["run"]["phase_reached"] == "cut" and m["run"]["cut_made"] and m["run"]["cut_short"] == "duration"
    assert "the cut was not finished" in r.stdout


def test_an_interrupt_inside_a_kernel_is_a_stop(monkeypatch):
    """An interrupt that lands inside a numba kernel reaches Python as a SystemError with the
    KeyboardInterrupt as its context (numba: "returned a result with an exception set"). The
    run records it as stopped: interrupted, keeping what it recorded."""
    from viscut.sim import loop, plant_side  # the loop's plant makes its object in plant_side

    real = plant_side.make_plant_object

    def plant(w, rng):
        obj = real(w, rng)
        settle = obj.settle
        calls = {"n": 0}

        def interrupted_settle(T, t):
            calls["n"] += 1
            if calls["n"] == 60:  # 0.6 s in, inside the solve
                try:
                    raise KeyboardInterrupt
                except KeyboardInterrupt:
                    raise SystemError("CPUDispatcher(<function solve>) returned a result with an exception set")
            return settle(T, t)

        obj.settle = interrupted_settle
        return obj

    monkeypatch.setattr(plant_side, "make_plant_object", plant)
    rec = loop.simulate(_short(), frame_path="inline")
    assert rec.status == "stopped: interrupted"
    assert len(rec.t) > 400  # what came before was kept


def test_sigint_at_a_chosen_step_stops_at_the_next(monkeypatch):
    """SIGINT raised in the middle of a step (here from inside the controller's frame
    handling) does not interrupt that step: the loop finishes it and stops before the next,
    with status stopped: interrupted and every record of the steps run so far."""
    from viscut.sim import loop

    real = loop.ControllerSide.on_frame
    state = {"n": 0}

    def on_frame(self, *a, **kw):
        state["n"] += 1
        if state["n"] == 20:
            signal.raise_signal(signal.SIGINT)
        return real(self, *a, **kw)

    monkeypatch.setattr(loop.ControllerSide, "on_frame", on_frame)
    before = signal.getsignal(signal.SIGINT)
    rec = loop.simulate(_short(), frame_path="inline")
    assert rec.status == "stopped: interrupted", rec.status
    assert state["n"] == 20  # no frame after the one that was interrupted
    assert signal.getsignal(signal.SIGINT) is before  # the handler is put back


@pytest.mark.parametrize("delay", [2.5, 4.0, 5.5])
@pytest.mark.slow
def test_ctrl_c_keeps_the_run_and_says_stopped(tmp_path, delay):
    """viscut run interrupted (SIGINT, as Ctrl-C sends it) at three times of the short run:
    exit 1, the console says the run stopped (never "failed"), metrics.json says stopped:
    interrupted with the run cut short, and the folder keeps the metrics, time series and
    plots."""
    out = tmp_path / "r"
    p = subprocess.Popen(
        [sys.executable, "-m", "viscut.cli", "run", "--out", str(out), "--no-video", *sets()],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    # the delay counts from the run's first phase (imports and setup take a machine-dependent time)
    head = ""
    while "t = " not in head and p.poll() is None:
        head += p.stderr.readline()
    time.sleep(delay)
    p.send_signal(signal.SIGINT)
    stdout, stderr = p.communicate(timeout=120)
    stderr = head + stderr
    if p.returncode == 0:
        pytest.skip("the run ended before the interrupt")
    assert p.returncode == 1, stderr
    assert "run stopped: interrupted" in stderr and "failed" not in stderr and "Traceback" not in stderr, stderr
    m = load(out)
    assert m["status"] == "stopped: interrupted" and m["run"]["cut_short"] == "interrupted"
    for f in ("metrics.json", "timeseries.csv", "scenario.toml"):
        assert (out / f).is_file(), f


def test_an_interrupt_during_setup_or_in_code_that_swallows_it_still_stops_the_run(monkeypatch, tmp_path):
    """Ctrl-C while the run is being set up (here: while the plant's object is built), and
    Ctrl-C delivered inside code that catches every exception (as some library code does): in
    both the run ends as stopped: interrupted with its folder written, instead of the signal
    being lost (the run then went on to the end) or the folder left without metrics."""
    import signal as sig

    from viscut.cli import main
    from viscut.sim import loop, plant_side  # the loop's plant makes its object in plant_side

    real = plant_side.make_plant_object

    def setup_interrupted(w, rng):
        sig.raise_signal(sig.SIGINT)
        return real(w, rng)

    monkeypatch.setattr(plant_side, "make_plant_object", setup_interrupted)
    out = tmp_path / "a"
    assert main(["run", "--no-video", "--out", str(out), *sets()]) == 1
    m = load(out)
    assert m["status"] == "stopped: interrupted" and m["run"]["ended_s"] == 0.0

    state = {"n": 0}

    def swallowing(w, rng):
        obj = real(w, rng)
        settle = obj.settle

        def s(T, t):
            state["n"] += 1
            if state["n"] == 30:
                try:
                    sig.raise_signal(sig.SIGINT)
                except BaseException:  # library code that swallows everything
                    pass
            return settle(T, t)

        obj.settle = s
        return obj

    monkeypatch.setattr(plant_side, "make_plant_object", swallowing)
    rec = loop.simulate(_short(), frame_path="inline")
    assert rec.status == "stopped: interrupted" and 0.27 < rec.sim_time < 0.30  # at the next step
