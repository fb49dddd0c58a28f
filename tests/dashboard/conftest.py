"""The dashboard tests' shared run (``dashboard.recorded``)."""

from __future__ import annotations

import pytest

from dashboard.recorded import Run, make_run


@pytest.fixture(scope="session")
def run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    return make_run(tmp_path_factory.mktemp("dashboard-run"))
