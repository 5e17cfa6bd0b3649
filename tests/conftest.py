"""Shared fixtures: the two example problems and their deterministic NMPCs, built once."""

from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest

from snmpc import Plant, Problem
from snmpc.examples.cancer import cancer_problem
from snmpc.examples.tanks import tanks_problem
from snmpc.nmpc import BatchSolver, DeterministicNMPC

DATA = Path(__file__).parent / "data"


def pytest_configure(config: pytest.Config) -> None:
    # A shell without job control starts a background job with SIGINT ignored, and the
    # library keeps an ignored SIGINT ignored (a batch worker leaves Ctrl-C to its
    # owner): the interrupt tests, and the processes they start, need it handled.
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """Folder of the paper's digitized data (drug profiles, histograms)."""
    return DATA


_BUILT: dict = {}


@pytest.fixture(scope="session")
def once():
    """``once(key, build)``: ``build()``'s result, built once per test process.

    For a parametrized module fixture whose objects are expensive (a campaign folder): pytest
    tears such a fixture down whenever the next test takes another parameter, and the tests
    reach a worker process in no fixed order, so one campaign would be run again and again.
    """

    def get(key, build):
        if key not in _BUILT:
            _BUILT[key] = build()
        return _BUILT[key]

    return get


@pytest.fixture(scope="session")
def tanks() -> Problem:
    """The two-tank problem with its default settings."""
    return tanks_problem()


@pytest.fixture(scope="session")
def cancer() -> Problem:
    """The paper's cancer-therapy problem with its default settings."""
    return cancer_problem()


@pytest.fixture(scope="session")
def tanks_nmpc(tanks: Problem) -> DeterministicNMPC:
    """A deterministic NMPC on the tanks problem (IPOPT), shared by read-only tests."""
    return DeterministicNMPC(tanks)


@pytest.fixture(scope="session")
def cancer_nmpc(cancer: Problem) -> DeterministicNMPC:
    """A deterministic NMPC on the cancer problem (IPOPT), shared by read-only tests."""
    return DeterministicNMPC(cancer)


class PredictorPlant(Plant):
    """A plant that is the controllers' nominal predictor: nothing to mispredict.

    It has a predictor of its own: an asynchronous controller's runs in its background
    thread while the plant steps, and a predictor is not meant to be shared across
    threads.
    """

    def __init__(self, problem: Problem) -> None:
        super().__init__(problem)
        self._predictor = BatchSolver(problem)

    def step(self, x, u):
        U = np.tile(np.asarray(u, dtype=float), (self.problem.horizon, 1))
        return self._predictor.predict_state(x, U, 1)


@pytest.fixture(scope="session")
def predictor_plant():
    """:class:`PredictorPlant`, for a closed loop whose state the controller predicts exactly."""
    return PredictorPlant
