"""A study file as a user writes one: a continuous bioreactor (a bioprocess, not medicine).

A chemostat with Monod kinetics (Bastin and Dochain, *On-line estimation and adaptive
control of bioreactors*, Elsevier, 1990): biomass ``X`` grows on the substrate ``S`` fed
at ``S_in``; the dilution rate ``D`` washes both out. Maximizing the biomass output
``D X`` pushes ``D`` up, which leaves substrate in the effluent: the constraint
``S <= S_max`` is active, and its position depends on the uncertain growth rate. The
tests load this file through ``tests/studies/bioreactor.py:experiment`` and ``:make``.
"""

import casadi as ca
import numpy as np

import snmpc

S_IN, S_MAX = 10.0, 0.5  # feed and effluent limit, g/L


def dynamics(x, u, w):
    mu_max, k_s, yield_ = w[0], w[1], w[2]
    X, S, D = x[0], x[1], u[0]
    mu = mu_max * S / (k_s + S)
    return ca.vertcat(mu * X - D * X, -mu * X / yield_ + D * (S_IN - S))


problem = snmpc.Problem(
    name="bioreactor",
    states=["biomass", "substrate"],
    inputs=["dilution"],
    parameters={"mu_max": 0.5, "k_s": 0.2, "yield": 0.5},
    dynamics=dynamics,
    stage_cost=lambda x, u, w: -u[0] * x[0] + 0.5 * u[0] ** 2,
    terminal_cost=lambda x, w: -2.0 * x[0],
    path_constraints=lambda x, u, w: x[1] - S_MAX,
    constraint_names=["substrate_max"],
    move_penalty=2.0,
    tau=0.5,
    horizon=8,
    u_lb=[0.0],
    u_ub=[0.5],
    x_lb=[0.0, 0.0],
    x_scale=[5.0, 0.5],
)


def productivity(run):
    """Mean biomass output D X over the run, g/(L h)."""
    X = run["x"].sel(state="biomass").values[1:]
    D = run["u"].sel(input="dilution").values
    return float(np.mean(D * X))


def make(spread=0.15, n_samples=4):
    """The bioreactor study with the growth parameters uncertain within +- spread."""
    box = snmpc.UniformSampler.relative(problem.w_nominal, spread)
    return snmpc.Experiment(
        problem=problem,
        x0=[2.0, 0.3],
        duration=6.0,
        apply_steps=2,
        plants=box,
        sampler=box,
        n_clusters=2,
        n_samples=n_samples,
        buffer_batches=2,
        rho=100.0,
        metrics=[snmpc.Metric("productivity", productivity, unit="g/(L h)", thresholds=(0.8,))],
        description="A chemostat: biomass output against substrate in the effluent",
        units={"biomass": "g/L", "substrate": "g/L", "dilution": "1/h"},
        time_unit="h",
        typical_by="productivity",
    )


experiment = make()
