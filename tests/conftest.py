"""Shared test helpers: where the shared real data lives."""
import os
from pathlib import Path

import pytest

DATA_ROOT = Path(os.environ.get("MOMENTBA_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()


def data_path(*parts) -> Path:
    """Path under the shared data folder; skips the test with a reason when it is absent."""
    p = DATA_ROOT.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"shared data not found: {p} (set MOMENTBA_DATA)")
    return p


@pytest.fixture
def shared_data():
    return data_path
