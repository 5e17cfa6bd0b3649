"""Shared fixtures: the two example problems and their deterministic NMPCs, built once."""

from __future__ import annotations

from pathlib import Path

import pytest

from snmpc import Problem
from snmpc.examples.cancer import cancer_problem
from snmpc.examples.tanks import tanks_problem
from snmpc.nmpc import DeterministicNMPC

DATA = Path(__file__).parent / "data"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """Folder of the paper's digitized data (drug profiles, histograms)."""
    return DATA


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
