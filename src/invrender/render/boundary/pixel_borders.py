"""The pixel-border term of the material form (interaction.py): attached surface points crossing pixel borders.

With the hits attached to their triangles, a pixel's samples follow the surface, so the image changes also where
the surface carries radiance across a pixel's border. For the weighted image sum_p w_p I_p, a border between
pixels p and q (unit normal n from p to q) contributes

    int_border (w_q - w_p) L(x) (n . v(x)) dl,

v the image velocity of the surface point seen at x (Reynolds' transport theorem applied to each pixel; the box
filter's derivative). Sampled by K stratified points on each unit border segment (pdf K per pixel of length),
each seen along its camera ray; the sky stays in the spatial parametrisation (v = 0) and carries no term, nor
does a surface that does not move.
"""

from __future__ import annotations

import torch

from ..interaction import attached_motion
from ..sampling import uniform
from ..world import World, camera_rays, trace
from .edges import EdgeSamples

STREAM_BORDERS = 0x5EED0003


def moving_objects(world: World) -> list[int]:
    """The objects whose surface can move in the image: all when a camera parameter requires gradients, else those
    whose vertices or pose do (every other attached velocity, and with it this term, is 0)."""
    camera = (world.fx, world.fy, world.cx, world.cy, world.R_c, world.t_c)
    if any(t.requires_grad for t in camera):
        return list(range(len(world.objects)))
    return [j for j, ow in enumerate(world.objects) if ow.world_vertices.requires_grad]


def border_points(H: int, W: int, K: int, seed: int, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """K stratified points on every unit segment of the pixel grid of an H x W image (the image's outline
    included) -> (points [N, 2] pixels, normals [N, 2]: +x across vertical borders, +y across horizontal ones)."""
    k = torch.arange(K, dtype=torch.float32)
    cols, rows = torch.arange(W + 1, dtype=torch.float32), torch.arange(H, dtype=torch.float32)
    vx = cols[:, None, None].expand(W + 1, H, K).reshape(-1)
    vy = (rows[None, :, None] + k[None, None, :] / K).expand(W + 1, H, K).reshape(-1)
    cols, rows = torch.arange(W, dtype=torch.float32), torch.arange(H + 1, dtype=torch.float32)
    hy = rows[:, None, None].expand(H + 1, W, K).reshape(-1)
    hx = (cols[None, :, None] + k[None, None, :] / K).expand(H + 1, W, K).reshape(-1)
    nv, nh = vx.shape[0], hx.shape[0]
    counter = torch.arange(nv + nh, dtype=torch.int64) + (b << 40)
    jitter = uniform(seed ^ STREAM_BORDERS, counter, 0) / K
    x = torch.cat([vx, hx + jitter[nv:]])
    y = torch.cat([vy + jitter[:nv], hy])
    n = torch.cat([torch.tensor([[1.0, 0.0]]).expand(nv, 2), torch.tensor([[0.0, 1.0]]).expand(nh, 2)])
    return torch.stack([x, y], -1), n


def pixel_border_samples(world: World, job, K: int) -> list[EdgeSamples]:
    """Edge samples of the pixel-border term, K per unit border segment in every view: for each point z, one
    sample a quarter pixel inside q (coef L / K) and one inside p (coef -L / K), both moving with the attached
    surface point seen at z."""
    moving = torch.tensor(moving_objects(world), dtype=torch.int64)
    if K == 0 or moving.numel() == 0:
        return []
    out = []
    for b in range(world.B):
        z, n = border_points(world.H, world.W, K, job.seed, b)
        bv = torch.full((z.shape[0],), b, dtype=torch.int64)
        with torch.no_grad():
            o, d = camera_rays(world, bv, z)
            hits = trace(world, bv, o, d, barycentrics=True)
            k = torch.isin(hits[1], moving).nonzero()[:, 0]
            if k.numel() == 0:
                continue
            z, n, bv, o, d = z[k], n[k], bv[k], o[k], d[k]
            hits = tuple(h[k] for h in hits)
            counter = k.to(torch.int64) + (b << 40)
            L, _, _ = job.radiance_from(world, counter, bv, o, d, job.seed ^ STREAM_BORDERS, hits=hits)
        motion = attached_motion(world, bv, hits[1], hits[2], hits[3])
        for sign in (1.0, -1.0):
            out.append(EdgeSamples(bv, motion + (z + 0.25 * sign * n), n, sign * L / K))
    return out
