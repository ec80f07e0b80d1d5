"""Shared fixtures. Helpers that several test files need live here."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.params import Params, load_default_params

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session")
def params() -> Params:
    return load_default_params()


@pytest.fixture(scope="session")
def root() -> Path:
    return ROOT


# --- preflight tests (test_preflight_*.py) -------------------------------------------------
@pytest.fixture(scope="module")
def zenoh_peer() -> Iterator[str]:
    """A Zenoh peer listening on a free loopback port (what preflight must reach)."""
    from companion.zenoh_session import ZenohOptions, open_session
    from tests.deploy_support import free_port

    ep = f"tcp/127.0.0.1:{free_port()}"
    with open_session(ZenohOptions(mode="peer", listen=(ep,))):
        yield ep


@pytest.fixture(scope="module")
def good_table(tmp_path_factory: pytest.TempPathFactory, params: Params) -> Path:
    """A valid orbit table for the default params (the stand-in map hash)."""
    from tests.deploy_support import make_table

    return make_table(tmp_path_factory.mktemp("tbl") / "orbit.table", params)
