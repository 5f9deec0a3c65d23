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


def interrupt_when_written(proc, path: Path, rows: int, interrupt, timeout_s: float = 120.0) -> int:
    """Wait until the subprocess `proc` has written more than `rows` lines to `path`, call
    `interrupt()` (e.g. send it SIGTERM), and return its exit code; kill it if it is still running
    at the end, fail the test if it ended before writing them."""
    import subprocess
    import time

    deadline = time.time() + timeout_s
    try:
        while time.time() < deadline:
            if path.exists() and len(path.read_text().splitlines()) > rows:
                break
            if proc.poll() is not None:
                pytest.fail(f"run ended early with {proc.returncode}")
            time.sleep(0.2)
        interrupt()
        return proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        pytest.fail("the run did not stop within 60 s of the interrupt")
    finally:
        if proc.poll() is None:
            proc.kill()

