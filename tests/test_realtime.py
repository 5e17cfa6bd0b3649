"""Real-time operation: the next batch in the background, deadlines, the loop API.

Every behaviour runs on two models of different fields: the paper's drug-delivery
problem (``m = 5`` inputs per update) and the two tanks (a process, ``m = 2`` here).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

import snmpc
from snmpc import ClusteredMPC, NominalMPC, Plant, simulate
from snmpc.examples import cancer, tanks
from snmpc.realtime import Deadline, WallClockPlant, run_realtime

MODELS = ("cancer", "tanks")


def _study(name: str) -> snmpc.Experiment:
    if name == "cancer":
        return cancer.experiment(preset="paper").replace(
            duration=10.0, n_samples=8, buffer_batches=2, solver="fast", certify_samples=0
        )
    return tanks.experiment(duration=24.0).replace(
        apply_steps=2, n_samples=8, buffer_batches=2, solver="fast", certify_samples=0
    )


def _controller(e: snmpc.Experiment, **timing) -> ClusteredMPC:
    return e.replace(**timing).controller("clustered", n_jobs=2)


@pytest.mark.parametrize("model", MODELS)
def test_async_with_an_exact_prediction_is_the_synchronous_controller(model, predictor_plant):
    e = _study(model)
    runs, buffers = {}, {}
    for mode in ("sync", "async"):
        ctrl = _controller(e, mode=mode)
        try:
            runs[mode] = simulate(
                ctrl, predictor_plant(e.problem), e.initial_state(0), n_steps=e.n_steps, seed=3
            )
            buffers[mode] = ctrl.buffer.data()
        finally:
            ctrl.close()
    sync, asyn = runs["sync"], runs["async"]
    # the same draws, warm starts and previous inputs: only the state could differ
    np.testing.assert_allclose(buffers["sync"].w, buffers["async"].w, rtol=0, atol=0)
    np.testing.assert_allclose(asyn["x"].values, sync["x"].values, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(asyn["u"].values, sync["u"].values, rtol=1e-7, atol=1e-9)
    prefetched = asyn["info_prefetched"].values
    assert prefetched[0] == 0 and np.all(prefetched[1:] == 1)
    assert np.max(asyn["info_prediction_error"].values) < 1e-9


@pytest.mark.parametrize("model", MODELS)
def test_async_predicts_the_state_and_records_the_error(model):
    e = _study(model)
    ctrl = _controller(e, mode="async")
    try:
        run = simulate(
            ctrl,
            Plant(e.problem, e.plant_parameters(1)),
            e.initial_state(1),
            n_steps=e.n_steps,
            seed=4,
        )
    finally:
        ctrl.close()
    err = run["info_prediction_error"].values
    assert err[0] == 0 and np.all(err[1:] > 0)  # the true plant is not the nominal model
    assert np.all(run["success"].values)
    summary = snmpc.run_summary(run)
    lat, upd = run["latency_time"].values, run["update_time"].values
    assert np.all(lat <= upd) and np.all(lat > 0)
    assert summary["latency_ms_median"] == pytest.approx(1e3 * np.median(lat))
    assert summary["latency_ms_p99"] == pytest.approx(1e3 * np.quantile(lat, 0.99))


def test_a_synchronous_controller_reports_its_whole_update_as_latency():
    e = _study("tanks")
    run = e.run("nominal", 0)
    np.testing.assert_array_equal(run["latency_time"].values, run["update_time"].values)
    ctrl = _controller(e)
    try:
        run = simulate(ctrl, Plant(e.problem), e.initial_state(0), n_steps=4)
    finally:
        ctrl.close()
    np.testing.assert_array_equal(run["latency_time"].values, run["update_time"].values)


def test_the_simulated_clock_keeps_the_samples_that_fit_in_sample_order():
    clock = Deadline(ms=10.0, iteration_ms=1.0)
    solved = np.ones(5, dtype=bool)
    ready = clock.ready(solved, np.array([3, 4, 2, 0, 5]))  # spent 3, 7, 9, 10, 15 ms
    np.testing.assert_array_equal(ready, [True, True, True, True, False])
    wall = Deadline(ms=10.0)
    np.testing.assert_array_equal(wall.ready(solved, np.full(5, 99)), solved)


@pytest.mark.parametrize("model", MODELS)
def test_a_simulated_deadline_misses_samples_deterministically(model):
    e = _study(model)
    # a few solves fit (the tanks' take more iterations): the others are missed
    timing = {"deadline_ms": {"cancer": 20.0, "tanks": 60.0}[model], "iteration_ms": 1.0}
    runs = []
    for n_jobs, mode in ((1, "sync"), (2, "sync"), (2, "async")):
        ctrl = e.replace(**timing, mode=mode).controller("clustered", n_jobs=n_jobs)
        try:
            runs.append(
                simulate(
                    ctrl,
                    Plant(e.problem, e.plant_parameters(0)),
                    e.initial_state(0),
                    n_steps=e.n_steps,
                    seed=5,
                )
            )
        finally:
            ctrl.close()
    missed = runs[0]["info_batch_missed"].values
    assert np.all(missed > 0) and missed.min() < e.n_samples
    # the simulated clock does not depend on the number of workers
    for key in ("x", "u", "info_batch_missed"):
        np.testing.assert_array_equal(runs[0][key].values, runs[1][key].values)
    assert snmpc.run_summary(runs[0])["batch_missed"] == int(missed.sum())
    assert np.all(runs[2]["info_batch_missed"].values > 0)


@pytest.mark.parametrize("model", MODELS)
def test_a_wall_deadline_that_nothing_meets_leaves_the_nominal_scenario(model):
    e = _study(model)
    ctrl = e.replace(deadline_ms=1e-6, clock="wall").controller("clustered", n_jobs=1)
    run = simulate(ctrl, Plant(e.problem), e.initial_state(0), n_steps=2 * e.apply_steps, seed=1)
    assert np.all(run["info_batch_missed"].values == e.n_samples)
    assert np.all(run["info_buffer_size"].values == 0)
    assert np.all(run["info_n_scenarios"].values == 1)  # the nominal parameters


def test_timing_settings_are_checked_before_anything_runs():
    e = _study("tanks")
    with pytest.raises(
        ValueError, match="deadline_ms=5.0 on the simulated clock needs iteration_ms"
    ):
        e.replace(deadline_ms=5.0)
    with pytest.raises(ValueError, match="unknown mode 'later'"):
        e.replace(mode="later")
    with pytest.raises(ValueError, match="iteration_ms=1.0 models the simulated clock"):
        e.replace(deadline_ms=5.0, iteration_ms=1.0, clock="wall")
    with pytest.raises(ValueError, match="deadline_ms must be > 0"):
        ClusteredMPC(e.problem, sampler=e.sampler, deadline_ms=-1, iteration_ms=1)
    ctrl = ClusteredMPC(e.problem, sampler=e.sampler, mode="async", apply_steps=2)
    with pytest.raises(
        ValueError, match="apply_steps=1, but controller 'clustered' runs in mode='async'"
    ):
        simulate(ctrl, Plant(e.problem), e.initial_state(0), n_steps=2, apply_steps=1)
    # the defaults leave a stored campaign's identity as it was
    assert "mode" not in e.to_dict() and e.replace(mode="async").to_dict()["mode"] == "async"


@pytest.mark.parametrize("model", MODELS)
def test_the_loop_api(model):
    e = _study(model)
    p, m = e.problem, e.apply_steps
    for ctrl in (
        NominalMPC(p, apply_steps=m, solver="fast"),
        ClusteredMPC(
            p,
            sampler=e.sampler,
            n_samples=8,
            buffer_batches=2,
            apply_steps=m,
            mode="async",
            n_jobs=1,
        ),
    ):
        with pytest.raises(RuntimeError, match=r"update\(\) before start\(\)"):
            ctrl.update(e.initial_state(0), 0.0)
        ctrl.start()
        plant = Plant(p)
        x = e.initial_state(0)
        for k in range(0, 3 * m, m):
            U = ctrl.update(x, k * p.tau)
            assert U.shape == (m, p.nu)
            assert np.all(U >= p.u_lb) and np.all(U <= p.u_ub)
            np.testing.assert_array_equal(U, np.clip(ctrl.last_plan.u[:m], p.u_lb, p.u_ub))
            for u in U:
                x = plant.step(x, u)
        ctrl.close()
        with pytest.raises(RuntimeError, match="before start"):
            ctrl.update(x, 3 * m * p.tau)


def test_an_input_takes_effect_when_it_arrives():
    e = _study("tanks")
    p = e.problem
    plant = Plant(p, e.plant_parameters(0))
    x0, u0, u1 = e.initial_state(0), np.array([0.02]), np.array([0.14])
    with WallClockPlant(plant, x0, period_s=0.2, u0=u0) as live:
        time.sleep(0.05)
        delay = live.apply([u1, u1], 0)
        x1 = live.measure(1, timeout=30)
        x2 = live.measure(2, timeout=30)
    assert 0 < delay < 1
    first = plant.advance(plant.advance(x0, u0, delay * p.tau), u1, (1 - delay) * p.tau)
    np.testing.assert_allclose(x1, first, rtol=1e-8)
    np.testing.assert_allclose(x2, plant.step(x1, u1), rtol=1e-8)
    assert 0 <= live.measurement_delay(1)


def test_a_plant_that_fails_on_its_own_clock_stops_the_run():
    e = _study("tanks")

    class Broken(Plant):
        def step(self, x, u):
            raise RuntimeError("CVODES gave up")

        advance = None

    run = run_realtime(
        NominalMPC(e.problem), Broken(e.problem), e.initial_state(0), period_s=0.01, n_steps=5
    )
    assert "CVODES gave up" in run.attrs["stopped"]
    assert run.sizes["step"] == 0


@pytest.mark.parametrize("model", MODELS)
def test_run_realtime_drives_the_loop_against_a_plant_on_its_own_clock(model):
    e = _study(model)
    ctrl = _controller(e, mode="async")
    n = 3 * e.apply_steps
    run = run_realtime(
        ctrl,
        Plant(e.problem, e.plant_parameters(0)),
        e.initial_state(0),
        period_s=0.05,
        n_steps=n,
        seed=2,
    )
    assert run.sizes["step"] == n and run.sizes["update"] == 3
    assert run.attrs["period_s"] == 0.05 and run.attrs["stopped"] == ""
    delay, measured = run["input_delay"].values, run["measurement_delay"].values
    assert np.all(delay >= measured) and np.all(measured >= 0)
    assert np.all(np.isfinite(run["x"].values))
    assert ctrl.batch._pool is None  # closed at the end
    summary = snmpc.run_summary(run)
    assert summary["n_updates"] == 3 and summary["latency_ms_median"] > 0


def test_the_readme_example_runs_as_written(capsys):
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme.split("## Real-time operation", 1)[1].split("\n## ", 1)[0]
    block = re.search(r"```py\n(.*?)```", section, flags=re.S).group(1)
    namespace: dict = {}
    exec(compile(block, "README.md", "exec"), namespace)
    assert namespace["run"].attrs["stopped"] == ""
    assert namespace["u"].shape == (1, 1)
    latency, delay = capsys.readouterr().out.strip().splitlines()[-1].split()
    assert float(latency) > 0 and float(delay) >= 0


def test_async_refresh_puts_the_batch_solved_at_the_measured_state_in_the_buffer(predictor_plant):
    # with an exact prediction the refreshed batch is the prefetched one: nothing changes
    e = _study("tanks")
    runs = {}
    for refresh in (False, True):
        ctrl = e.replace(mode="async", async_refresh=refresh).controller("clustered", n_jobs=2)
        try:
            runs[refresh] = simulate(
                ctrl, predictor_plant(e.problem), e.initial_state(0), n_steps=8, seed=2
            )
        finally:
            ctrl.close()
    np.testing.assert_allclose(runs[True]["x"].values, runs[False]["x"].values, rtol=1e-9)
    # against the true plant the newest batch in the buffer starts where the plant was
    ctrl = e.replace(mode="async", async_refresh=True).controller("clustered", n_jobs=2)
    try:
        plant = Plant(e.problem, e.plant_parameters(3))
        x = e.initial_state(3)
        ctrl.reset(1)
        ctrl.start()
        for k in range(3):
            U = ctrl.update(x, k * e.apply_steps * e.problem.tau)
            measured = x.copy()
            for u in U:
                x = plant.step(x, u)
        ready = ctrl._ahead.result()  # the next update's buffer, made in the background
        newest = ready.buffer.batches[-2]  # before the next update's own batch
        np.testing.assert_array_equal(newest.x, measured)
        assert ready.buffer.batches[-1].t == 3 * e.apply_steps * e.problem.tau
    finally:
        ctrl.close()
