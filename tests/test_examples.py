"""The example scripts under examples/ keep running (the notebooks have tests/test_notebooks.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.parametrize("world", ["default", "hard"])
def test_synthetic_world_example(tmp_path, world):
    proc = subprocess.run([sys.executable, str(ROOT / "examples" / "synthetic_world.py"), "--out", str(tmp_path),
                           "--world", world], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    for preset in ("vehicle", "quadruped", "drone", "drone_high", "kitti_hdl64", "nuscenes_hdl32"):
        assert preset in proc.stdout
        png = tmp_path / f"bev_{preset}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert (tmp_path / "car_close_up.png").stat().st_size > 10_000
