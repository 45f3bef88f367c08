"""ir.optim.scene_optimizer: Adam / SGD over scene parameters chosen by name, each with its own learning rate."""

from __future__ import annotations

import pytest
import torch

import invrender as ir
from invrender.models import icosphere

CAMERA = ir.Camera.look_at((0, 0, 4), (0, 0, 0), (0, 1, 0), 40.0, 20, 20)


def _scene(albedo, intensity: float = 30.0) -> ir.Scene:
    return ir.Scene([ir.Object(icosphere(2), ir.Diffuse(albedo))], [ir.PointLight((2.0, 2.0, 4.0), intensity)],
                    CAMERA)


def test_adam_recovers_an_albedo_through_the_objective():
    target = ir.render(_scene((0.2, 0.6, 0.4)), spp=16, seed=0)
    scene = _scene((0.5, 0.5, 0.5))
    optimizer = ir.optim.scene_optimizer(scene, {"objects.*.material.albedo": 0.03})
    assert [g["name"] for g in optimizer.param_groups] == ["objects.0.material.albedo"]
    objective = ir.losses.Objective({"photo": (lambda image: ir.losses.l2(image, target), 1.0)})
    for k in range(50):
        optimizer.zero_grad()
        objective(k, ir.render(scene, spp=4, seed=k)).backward()
        optimizer.step()
    albedo = scene.objects[0].material.albedo.detach()
    assert torch.allclose(albedo, torch.tensor([0.2, 0.6, 0.4]), atol=0.03), albedo
    assert objective.history[-1]["total"] < objective.history[0]["total"] / 20


def test_sgd_groups_carry_their_own_learning_rates():
    scene = _scene(0.5)
    optimizer = ir.optim.scene_optimizer(scene, {"objects.0.material.albedo": 0.1, "lights.0.intensity": 2.0},
                                         method="sgd", momentum=0.5)
    assert [(g["name"], g["lr"], g["momentum"]) for g in optimizer.param_groups] == [
        ("objects.0.material.albedo", 0.1, 0.5), ("lights.0.intensity", 2.0, 0.5)]
    assert scene.lights[0].intensity.requires_grad and scene.objects[0].material.albedo.requires_grad


def test_bad_requests_name_the_argument():
    scene = _scene(0.5)
    with pytest.raises(ValueError, match="'objects.0.albedo' names no scene parameter"):
        ir.optim.scene_optimizer(scene, {"objects.0.albedo": 0.1})
    with pytest.raises(ValueError, match="expected a finite learning rate > 0"):
        ir.optim.scene_optimizer(scene, {"lights.0.intensity": -1.0})
    with pytest.raises(ValueError, match="method: expected one of"):
        ir.optim.scene_optimizer(scene, {"lights.0.intensity": 1.0}, method="lbfgs")
    with pytest.raises(ValueError, match="matched by two entries"):
        ir.optim.scene_optimizer(scene, {"lights.*": 1.0, "lights.0.intensity": 1.0})
    assert not any(t.requires_grad for t in scene.parameters().values())  # a refused call changes nothing
