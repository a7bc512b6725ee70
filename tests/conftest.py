import sys
from pathlib import Path

import pytest

import common  # noqa: F401  (first: it sets the BLAS thread count before numpy loads)

sys.path.insert(0, str(Path(__file__).resolve().parent))


@pytest.fixture(autouse=True)
def _stop_leftover_launches():
    """A failing graph test must not leave its graph running into the next test."""
    yield
    from test_graph import Launch
    Launch.stop_all()
