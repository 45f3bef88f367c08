"""First-order optimisers (Adam, SGD) over scene parameters chosen by name, each with its own learning rate."""

from __future__ import annotations

import fnmatch
import math
from collections.abc import Mapping

import torch

from ..scene.scene import Scene

METHODS = {"adam": torch.optim.Adam, "sgd": torch.optim.SGD}


def scene_optimizer(scene: Scene, learning_rates: Mapping[str, float], method: str = "adam",
                    **options) -> torch.optim.Optimizer:
    """A torch optimizer over the scene parameters named in `learning_rates`, {name or glob pattern: lr}, one
    parameter group per name (e.g. {"objects.0.material.albedo": 1e-2, "lights.*.intensity": 0.5}). The chosen
    tensors are the scene's own, made to require gradients in place, so `ir.render(scene)` sees every step.
    method: "adam" or "sgd"; options go to the torch optimizer (betas, momentum, weight_decay, ...)."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected an ir.Scene, got {type(scene).__name__}")
    if method not in METHODS:
        raise ValueError(f"method: expected one of {sorted(METHODS)}, got {method!r}")
    if not isinstance(learning_rates, Mapping) or not learning_rates:
        raise ValueError("learning_rates: expected a non-empty dict {parameter name or pattern: learning rate}")
    params = scene.parameters()
    groups, taken = [], set()
    for pattern, lr in learning_rates.items():
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not math.isfinite(lr) or lr <= 0:
            raise ValueError(f"learning_rates[{pattern!r}]: expected a finite learning rate > 0, got {lr!r}")
        names = [n for n in params if fnmatch.fnmatchcase(n, pattern)]
        if not names:
            raise ValueError(f"learning_rates: {pattern!r} names no scene parameter; expected one of {sorted(params)}")
        for name in names:
            if name in taken:
                raise ValueError(f"learning_rates: {name!r} is matched by two entries; give each parameter one rate")
            taken.add(name)
            t = params[name]
            if not t.is_floating_point():
                raise ValueError(f"{name}: expected a floating-point tensor, got dtype {t.dtype}")
            if not t.is_leaf:
                raise ValueError(f"{name}: is computed from other tensors (not a leaf), so an optimizer cannot step "
                                 "it; give the scene a leaf tensor (e.g. x.detach().clone()) and optimize that")
            groups.append({"params": [t], "lr": float(lr), "name": name})
    for g in groups:  # only once every request is valid: a refused call leaves the scene as it was
        g["params"][0].requires_grad_(True)
    return METHODS[method](groups, **options)
