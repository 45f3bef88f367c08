"""Per-pixel derivative images dI/dtheta . v along tangent directions v, by forward-mode autodiff.

The same replay as the reverse pass (render.py), with dual numbers instead of a backward: the forward pass fixes
the samples and their visibility, then each direction re-evaluates the hits with tangents attached, and the edge
samples add their boundary contributions coef_k (n_k . dx_k/dtheta . v) to the pixels they land in. This is what
an exact Jacobian of image features needs (one pass per parameter, any number of pixels), and what gradcheck
shows next to its finite differences.
"""

from __future__ import annotations

import torch
import torch.autograd.forward_ad as fwAD

from ..scene.scene import Scene
from . import boundary as boundary_terms
from .render import ForwardRecord, forward_pass, make_job, moved_objects


def render_derivatives(scene: Scene, directions: list[dict[str, torch.Tensor]], spp: int = 16, seed: int = 0,
                       boundary: bool = True, backend: str = "auto", chunk_size: int = 1 << 20,
                       boundary_samples: int | None = None, forward: ForwardRecord | None = None,
                       clean: bool = True) -> tuple[torch.Tensor, torch.Tensor]:
    """The image I(theta) and its directional derivatives dI/dtheta . v_k.

    directions: K dicts {parameter name (see Scene.parameters()) -> tangent tensor of that parameter's shape};
    parameters a direction leaves out do not move. Returns (image [..., H, W, 3], d_images [K, ..., H, W, 3]),
    the leading view dim present as in ir.render. Interior and (with `boundary`) boundary terms are included;
    same samples as ir.render(scene, spp=spp, seed=seed). forward: a `forward_record` of this same scene at the
    same parameter values, spp, seed and chunk_size (e.g. the solver's last trial render), replayed instead of
    rendering the image again. clean: as in ir.render.
    """
    if not isinstance(directions, (list, tuple)) or not all(isinstance(d, dict) for d in directions):
        raise ValueError("directions: expected a list of {parameter name: tangent tensor} dicts")
    job = make_job(scene, "direct", spp, seed, (), boundary, backend, chunk_size, boundary_samples, clean)
    P = {k: v.detach() for k, v in scene.parameters().items()}
    for k, d in enumerate(directions):
        for name, v in d.items():
            if name not in P:
                raise ValueError(f"directions[{k}]: {name!r} is not a scene parameter; expected one of {sorted(P)}")
            if not isinstance(v, torch.Tensor) or v.shape != P[name].shape:
                raise ValueError(f"directions[{k}][{name!r}]: expected a tensor of shape {list(P[name].shape)}, "
                                 f"got {getattr(v, 'shape', type(v).__name__)}")
    camera = scene.cameras[0]
    if directions:
        job.keep_samples()  # the 1 + K passes replay the same samples: draw them once
    if forward is None:
        image = forward_pass(job, P)
    else:
        if (forward.spp, forward.seed, forward.chunk) != (spp, seed, job.chunk):
            raise ValueError(f"forward: recorded with spp={forward.spp}, seed={forward.seed}, chunk_size="
                             f"{forward.chunk}; this call asks for spp={spp}, seed={seed}, chunk_size={job.chunk}")
        B = scene.batch_size
        if tuple(forward.image.shape) != (B, camera.height, camera.width, 3):
            raise ValueError(f"forward: a record of images {list(forward.image.shape)}, this scene renders "
                             f"{[B, camera.height, camera.width, 3]}")
        image, job.cache = forward.image, forward.cache
    out = []
    for d in directions:
        moved = moved_objects(d)
        with fwAD.dual_level():
            Pd = {n: fwAD.make_dual(P[n], d[n].to(P[n].dtype)) if n in d else P[n] for n in P}
            world = job.world(Pd)
            dI = torch.zeros(world.B * world.H * world.W, 3)
            for i, b, pix, px, cached in job.replay_inputs(world, moved):
                L, _, _ = job.radiance(world, i, b, px, cached)
                tangent = fwAD.unpack_dual(L).tangent
                if tangent is not None:
                    dI.index_add_(0, pix, tangent / job.spp)
        out.append(dI)
    if job.boundary and directions:
        _add_boundary_derivatives(job, P, directions, out)
    out = [dI.reshape(image.shape) for dI in out]
    d_images = torch.stack(out) if out else torch.zeros(0, *image.shape)
    if scene.batch_size == 1 and not scene.batched:
        return image[0], d_images[:, 0]
    return image, d_images


def _add_boundary_derivatives(job, P: dict[str, torch.Tensor], directions: list[dict[str, torch.Tensor]],
                              out: list[torch.Tensor]) -> None:
    """Add the boundary terms coef_k (dm_k/dtheta . v) of every direction v to the flat images `out`, sampling the
    edges and evaluating their jumps once: with m = n . x(theta) of all samples, J v = d/du [(d(u . m)/dtheta) . v]
    (u a dummy vector, the inner derivative kept as a graph), one cheap backward per direction."""
    names = sorted({n for d in directions for n in d})
    with torch.enable_grad():
        leaves = {n: P[n].clone().requires_grad_(True) for n in names}
        world = job.world({**P, **leaves})
        for S in boundary_terms.all_samples(world, job):
            m = S.normal_motion()
            if not m.requires_grad:
                continue
            pix, inside = S.pixels(world)
            coef = S.coef.detach()[inside]
            u = torch.zeros_like(m, requires_grad=True)
            grads = torch.autograd.grad((u * m).sum(), [leaves[n] for n in names], create_graph=True,
                                        allow_unused=True)
            for dI, d in zip(out, directions):
                gv = sum((g * d[n].to(g.dtype)).sum() for g, n in zip(grads, names) if g is not None and n in d)
                if not torch.is_tensor(gv) or not gv.requires_grad:
                    continue
                motion, = torch.autograd.grad(gv, u, retain_graph=True)
                dI.index_add_(0, pix[inside], coef * motion[inside, None])
