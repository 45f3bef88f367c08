"""Boundary terms (placeholder until the edge samplers land)."""

import torch


def boundary_loss(world, job, grad_img):
    return torch.zeros(())
