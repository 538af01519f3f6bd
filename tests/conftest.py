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
