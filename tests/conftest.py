"""Shared test helpers: where the shared real data lives."""
import importlib.util
import os
from pathlib import Path

import pytest

DATA_ROOT = Path(os.environ.get("MOMENTBA_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data")).resolve()


def load_script(relative_path: str):
    """The module of a repository script that is not part of the package (``eval/fault_runs.py``),
    loaded from its file under the repository root."""
    path = Path(__file__).resolve().parents[1] / relative_path
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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



def textured_folder(folder: Path, frames: int = 2, shift=(2, 1)) -> Path:
    """An image-folder sequence (no labels, no ground truth) of 160x120 crops of a smooth random
    texture, frame i shifted by i * shift (x, y) px, with its camera.yaml."""
    import cv2
    import numpy as np

    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    sx, sy = shift
    texture = cv2.GaussianBlur(rng.uniform(0, 255, (120 + frames * abs(sy) + 1, 160 + frames * abs(sx) + 1))
                               .astype(np.float32), (0, 0), 2.0)
    for i in range(frames):
        crop = texture[i * abs(sy):i * abs(sy) + 120, i * abs(sx):i * abs(sx) + 160]
        cv2.imwrite(str(folder / f"{i:06d}.png"), np.clip(crop, 0, 255).astype(np.uint8))
    (folder / "camera.yaml").write_text("fx: 100\nfy: 100\ncx: 80\ncy: 60\nwidth: 160\nheight: 120\n")
    return folder


@pytest.fixture
def one_torch_thread():
    """Training and tracking steps with one torch thread: two OpenMP threads on the shared two cores
    made training steps 10-100x slower."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def procedural_frames(folder: Path, frames: int, shape, seed: int = 0) -> Path:
    """`frames` grey PNG frames of shape (H, W) of procedural texture (`train.procedural`) in `folder`,
    named like the handheld clip (%06d.png): a stand-in for a real image folder."""
    import cv2
    import numpy as np

    from momentba_plugin.train.procedural import procedural_image

    rng = np.random.default_rng(seed)
    for k in range(frames):
        cv2.imwrite(str(folder / f"{k:06d}.png"), (procedural_image(rng, *shape) * 255).astype(np.uint8))
    return folder
