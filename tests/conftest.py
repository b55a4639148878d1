"""Shared fixtures: small, deterministic episodes drawn from the generator."""

from __future__ import annotations

import pytest

from comatrack.sim.generate import sample_episode


@pytest.fixture(scope="session")
def stt_episode():
    return sample_episode("stt", "val", 0, seed=0)


@pytest.fixture(scope="session")
def dt_episode():
    return sample_episode("dt", "val", 1, seed=0)


@pytest.fixture(scope="session")
def duel_episode():
    return sample_episode("duel-random", "val", 0, seed=0)
