"""Shared fixtures. Helpers that several test files need live here."""

from __future__ import annotations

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
