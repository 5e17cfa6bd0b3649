"""The paper's cancer example: normalization, Table tab2, replay of the paper's nominal profile."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.integrate import solve_ivp

from snmpc import NominalMPC, Plant, simulate
from snmpc.examples import cancer as cm

#: Table tab2 of the paper, transcribed from its LaTeX (eq. defw gives the order).
PAPER_TABLE = {
    "a": 0.25,
    "b": 1.02e-14,
    "c1": 4.41e-10,
    "k3": 6e-1,
    "delta": 1.2e-2,
    "k2": 6e-1,
    "s2": 7.5e6,
    "gamma0": 9e-1,
    "g": 1.5e-2,
    "r": 4.0e-2,
    "p0": 2e-11,
    "k1": 8e-1,
    "s1": 1.2e7,
}
PAPER_ORDER = ("a", "b", "c1", "k3", "delta", "k2", "s2", "gamma0", "g", "r", "p0", "k1", "s1")


def _nominal_histogram_range(data_dir):
    h = pd.read_csv(data_dir / "terminal_tumor_histogram.csv")
    nom = h[(h["controller"] == "nominal") & (h["height_normalized_to_max_bin"] > 0)]
    assert len(nom) > 0
    return float(nom["bin_position"].min()), float(nom["bin_position"].max())


def _nominal_profile(data_dir):
    d = pd.read_csv(data_dir / "nominal_drug_delivery.csv")
    assert list(d.columns) == ["t", "u1", "u2"]
    return d


def test_parameters_are_the_papers():
    assert cm.PARAMETER_NAMES == PAPER_ORDER
    assert tuple(cm.NOMINAL) == PAPER_ORDER
    for name, value in PAPER_TABLE.items():
        assert cm.NOMINAL[name] == pytest.approx(value, rel=1e-12), name
    assert cm.H_CELLS == pytest.approx(2.02e1, rel=1e-12)  # h of Table tab2, kept fixed


def test_problem_settings_are_the_papers(cancer):
    assert cancer.parameters == PAPER_ORDER
    np.testing.assert_array_equal(cancer.w_nominal, [PAPER_TABLE[k] for k in PAPER_ORDER])
    assert (cancer.nx, cancer.nu, cancer.nw, cancer.nc) == (4, 2, 13, 1)
    assert cancer.tau == 0.2 and cancer.horizon == 10  # tau = 0.2 day, N = 10 (2 days)
    np.testing.assert_array_equal(cancer.u_lb, [0.0, 0.0])
    np.testing.assert_array_equal(cancer.u_ub, [5.0, 1.0])
    np.testing.assert_array_equal(cm.X0, [1.0, 0.15, 0.0, 1.0])
    np.testing.assert_array_equal(cm.STATE_SCALE, [1e9, 1e9, 1.0, 1e9])
    assert cm.X2_MIN == 0.05
    # constraint x2 >= x2_min written c = x2_min - x2 <= 0
    x = np.array([0.3, 0.07, 0.1, 0.2])
    assert float(cancer.constraints(x, [0, 0], cancer.w_nominal)) == pytest.approx(0.05 - 0.07)
    # cost: stage x1 + rho_u (u1 + u2), terminal rho_f x1 (rho_f = 1000, rho_u = 1)
    assert float(cancer.stage(x, [2.0, 0.5], cancer.w_nominal, [0, 0])) == pytest.approx(0.3 + 2.5)
    assert float(cancer.terminal(x, cancer.w_nominal)) == pytest.approx(300.0)


def test_normalized_rhs_is_rescaled_unnormalized(cancer):
    rng = np.random.default_rng(20240601)
    D = cm.STATE_SCALE
    w_bar = cancer.w_nominal
    for _ in range(50):
        x = rng.uniform([1e-4, 1e-3, 0.0, 1e-4], [2.0, 1.0, 3.0, 2.0])
        u = rng.uniform(cancer.u_lb, cancer.u_ub)
        w = w_bar * (1 + 0.2 * rng.standard_normal(13)).clip(0.2)
        got = np.asarray(cancer.f(x, u, w)).reshape(-1)
        ref = cm.unnormalized_rhs(D * x, u, w) / D
        np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-14)
        # normalized_rhs is the dynamics the problem was built from
        direct = np.asarray(cm.normalized_rhs(x, u, w), dtype=float).reshape(-1)
        np.testing.assert_allclose(got, direct, rtol=1e-12, atol=1e-15)


def test_replay_of_paper_nominal_delivery(cancer, data_dir):
    d = _nominal_profile(data_dir)
    t = d["t"].to_numpy()
    np.testing.assert_allclose(np.diff(t), cancer.tau, atol=1e-9)  # one row per period
    assert t[0] == 0.0 and (len(t) * cancer.tau) == pytest.approx(40.0)  # 40 days
    U = d[["u1", "u2"]].to_numpy()
    X = Plant(cancer).run(cm.X0, U)
    assert X.shape == (201, 4)
    lo, hi = _nominal_histogram_range(data_dir)
    assert lo <= X[-1, 0] <= hi, (X[-1, 0], lo, hi)
    x2_min = X[:, 1].min()
    assert cm.X2_MIN - 1e-4 <= x2_min <= cm.X2_MIN + 1e-3, x2_min


def test_nominal_closed_loop_under_the_paper_reading(data_dir):
    """Nominal MPC on the nominal patient, 40 days, m = 5 (paper Section 4.2).

    The paper's nominal closed loop (its Figure TheUnominal, the profile replayed above)
    keeps x2 at its bound 0.05, applies u1 = 5 throughout and ends with x1 inside the
    nominal histogram. On the nominal patient the plant is the controller's model, so
    under the ``paper`` preset (rho = 1e7, |u| weighing only u2), solved with IPOPT as
    in REPRODUCTION.md, this run does the same.
    """
    study = cm.experiment(preset="paper").replace(solver="ipopt", certify_samples=0)
    assert (study.rho, study.parameters["u_weights"]) == (1e7, [0.0, 1.0])
    ds = study.run("nominal")  # the nominal plant
    assert int(ds.sizes["step"]) == 200
    assert bool(ds["success"].all())
    x = ds["x"].values
    assert abs(x[:, 1].min() - cm.X2_MIN) < 1e-3, x[:, 1].min()
    np.testing.assert_allclose(ds["u"].values[:, 0], 5.0, atol=1e-4)
    lo, hi = _nominal_histogram_range(data_dir)
    assert lo <= x[-1, 0] <= hi, (x[-1, 0], lo, hi)


def test_literal_reading_lets_the_nominal_mpc_break_the_bound(cancer):
    """With rho = 10 on g in normalized units the slack costs ~1e-3 against ~1e2 of tumor
    cost, so the nominal MPC keeps the chemotherapy on and x2 ends far below 0.05."""
    ds = simulate(NominalMPC(cancer), Plant(cancer), cm.X0, duration=40.0, apply_steps=5)
    assert ds["x"].values[:, 1].min() < cm.X2_MIN - 0.02
    assert float(ds["slack_max"].max()) > 0.02


@pytest.mark.parametrize(
    ("x0", "u"),
    [
        (cm.X0, [5.0, 1.0]),
        (np.array([0.2, 0.06, 0.5, 0.3]), [5.0, 1.0]),
        (np.array([1e-3, 0.1, 1.0, 0.5]), [0.0, 1.0]),
    ],
)
def test_plant_agrees_with_predictor_and_is_more_accurate(cancer, x0, u):
    w = cancer.w_nominal

    def rhs(_t, x):
        return np.asarray(cancer.f(x, u, w)).reshape(-1)

    ref = solve_ivp(rhs, (0.0, cancer.tau), x0, method="DOP853", rtol=1e-13, atol=1e-15).y[:, -1]
    rk4 = np.asarray(cancer.step(x0, u, w)).reshape(-1)
    plant = Plant(cancer).step(x0, u)
    tight = Plant(cancer, rtol=1e-13, atol=1e-15).step(x0, u)
    err_rk4 = np.max(np.abs(rk4 - ref))
    err_plant = np.max(np.abs(plant - ref))
    assert np.max(np.abs(tight - ref)) < 1e-10  # two independent references agree
    assert err_rk4 < 1e-5  # the predictor is a good approximation over one period ...
    assert err_plant < 1e-8  # ... the plant is accurate ...
    assert err_plant < err_rk4 / 10  # ... and clearly more accurate than the predictor


def test_sample_patient_is_seeded_and_positive():
    a = cm.sample_patient(7)
    b = cm.sample_patient(7)
    c = cm.sample_patient(8)
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)
    assert a.shape == (13,) and np.all(a > 0)


def test_bad_u_weights():
    with pytest.raises(ValueError, match=r"u_weights.*-1"):
        cm.cancer_problem(u_weights=(1.0, -1.0))
