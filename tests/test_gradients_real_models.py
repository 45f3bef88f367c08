"""Slow: ir.gradcheck on the CAD spacecraft of ../shared/data (ISS, CubeSat, Atlas V), translation and rotation,
in the sunlit view of benchmarks/bench_gradients_cad.py (the same scene builder). Skipped where the data is
absent. gradcheck passes a component when autodiff and central differences agree within 4 standard errors of
both or 2 %, so a noisy estimate passes and a biased one fails. The ISS's and the Atlas V's rotations failed
this by 4-5 standard errors until the hit points were computed in float64 and the edge samples densified
(Atlas V z: +283 +- 19 against FD +181 +- 8, now +219 +- 19; largest z now 2.2 and 2.5)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from invrender.diagnostics.gradcheck import gradcheck

BENCH = Path(__file__).resolve().parent.parent / "benchmarks"
sys.path.insert(0, str(BENCH))
import bench_gradients_cad as cad  # noqa: E402

CASES = [(model, f"objects.0.pose.{q}") for model in ("iss", "cubesat", "atlas_v") for q in ("translation", "rotation")]


@pytest.mark.slow
@pytest.mark.parametrize("model,name", CASES)
def test_gradcheck_on_a_real_model(model, name):
    if not cad.model_path(model).is_file():
        pytest.skip(f"{cad.model_path(model)} is absent (the shared data folder is not here)")
    scene = cad.view_scene(cad.load_model(model, "file"), model, "sunlit", 96, 96)
    step = 0.01 * float(scene.objects[0].pose.translation.detach().norm()) if name.endswith("translation") else 0.01
    result = gradcheck(scene, name, spp=16, seeds=6, step=step)
    assert result.passed, str(result)
