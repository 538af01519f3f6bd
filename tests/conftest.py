from __future__ import annotations

import pytest

from tests.helpers.bus import Router, session_for


@pytest.fixture
def router():
    r = Router().start()
    try:
        yield r
    finally:
        r.stop()


@pytest.fixture
def session(router):
    with session_for(router) as s:
        yield s


def pytest_sessionstart(session):
    # Compile (or load) the evolution kernels once, before any test starts evolver
    # processes: on a fresh machine each would otherwise compile them at the same time.
    from mdb.evolution.kernels import warm

    warm()
