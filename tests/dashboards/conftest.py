"""The dashboards' test modules all read one database (support/dashboards_data.py), built once a session."""
from __future__ import annotations

import pytest

from support.dashboards_data import shared_database


@pytest.fixture(scope="session")
def db(tmp_path_factory) -> str:
    return shared_database(tmp_path_factory)
