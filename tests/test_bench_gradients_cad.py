"""Smoke test of benchmarks/bench_gradients_cad.py: its quick mode on the CubeSat runs and writes its results."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
CUBESAT = REPO.parent / "shared" / "data" / "spacecraft" / "cubesat.glb"


def _mitsuba_missing() -> str | None:
    try:
        from invrender.backends.mitsuba import load_mitsuba

        load_mitsuba()
        return None
    except Exception as exc:
        return f"Mitsuba 3 unavailable: {exc}"


@pytest.mark.slow
def test_quick_mode_on_the_cubesat(tmp_path: Path) -> None:
    if not CUBESAT.is_file():
        pytest.skip(f"{CUBESAT} is absent")
    reason = _mitsuba_missing()
    if reason:
        pytest.skip(reason)
    cmd = [sys.executable, str(REPO / "benchmarks" / "bench_gradients_cad.py"), "--quick", "--models", "cubesat",
           "--out", str(tmp_path)]
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "bench_gradients_cad.json").read_text())
    assert [(r["model"], r["view"], r["size"]) for r in result["rows"]] == [("cubesat", "sunlit", 64)]
    row = result["rows"][0]
    for name in ("autodiff", "interior", "boundary", "own_fd", "own_fd_half", "mitsuba_fd", "mitsuba_projective"):
        assert all(math.isfinite(x) for x in row[name]["t"] + row[name]["w"]), name
    assert row["mitsuba_fd"]["seeds"] == row["own_fd"]["seeds"] == row["own_fd_half"]["seeds"] == 2
    assert row["fd_step_px"] in (1.0, 0.5) and isinstance(row["step_dependent"], bool)
    assert all(math.isfinite(row[f"err_{k}"][q]) for k in ("autodiff", "own_fd") for q in ("t", "w"))
    assert 0 <= row["image_bias"] <= row["image_rrmse"] + 1e-12
    assert result["forward"][0]["model"] == "cubesat" and result["forward"][0]["clean_s"] > 0
    assert result["jacobian"] is None  # the ISS check runs only with the ISS among the models
    text = (tmp_path / "bench_gradients_cad.md").read_text()
    assert "| cubesat | sunlit | 64 | t |" in text and result["commit"] in text
