"""Losses for inverse rendering: photometric (L1, L2, Huber, SSIM), perceptual (MobileNetV2 feature maps), mesh
regularizers (Laplacians, edge length, normal consistency), sparsity, and weights on schedules combined by an
Objective: L = L_photo + lambda_perc L_perc + lambda_smooth L_smooth + lambda_spar |theta|_1."""

from .perceptual import PerceptualLoss
from .photometric import huber, l1, l2, ssim, ssim_loss, ssim_map
from .regularizers import cotangent_laplacian, edge_length, normal_consistency, sparsity, uniform_laplacian
from .schedule import Constant, Cosine, Linear, Objective, Schedule, Step

__all__ = ["Constant", "Cosine", "Linear", "Objective", "PerceptualLoss", "Schedule", "Step", "cotangent_laplacian",
           "edge_length", "huber", "l1", "l2", "normal_consistency", "sparsity", "ssim", "ssim_loss", "ssim_map",
           "uniform_laplacian"]
