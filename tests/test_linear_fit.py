"""`fit(..., FitSettings(solver="linear"))` (tasks/linear_fit.py): an albedo texture solved by reweighted least
squares with conjugate gradients; its smoothness term against hand values; resume; refusals."""

import math

import pytest
import torch

import invrender as ir
from invrender.models.primitives import rectangle
from invrender.tasks.fit import FitInterrupted, FitSettings, fit
from invrender.tasks.linear_fit import CHARBONNIER_EPS, _Regulariser, charbonnier_tv

LIGHT = [ir.DirectionalLight((0.0, 0.0, -1.0), 3.0), ir.EnvironmentLight(0.2)]


def _checker() -> torch.Tensor:
    yy, xx = torch.meshgrid(torch.arange(8), torch.arange(8), indexing="ij")
    return torch.where(((yy // 4 + xx // 4) % 2 == 0)[..., None], torch.tensor([0.8, 0.3, 0.2]),
                       torch.tensor([0.2, 0.5, 0.7]))


def _rectangle(material) -> ir.Scene:
    cams = [ir.Camera.look_at(eye=(x, 0.2, 2.6), target=(0, 0, 0), up=(0, 1, 0), fov_y_deg=45, width=40, height=40)
            for x in (-0.4, 0.4)]
    return ir.Scene([ir.Object(rectangle(), material)], LIGHT, cams)


def _targets(spp: int = 64) -> torch.Tensor:
    with torch.no_grad():
        return ir.render(_rectangle(ir.Diffuse(_checker())), spp=spp, seed=1000)


def test_charbonnier_tv_by_hand_and_its_quadratic_limit():
    A = torch.tensor([[[0.0], [0.3]], [[0.1], [0.1]]])  # differences: v (0.1, -0.2), h (0.3, 0.0)
    e = CHARBONNIER_EPS
    rho = [e * e * (math.sqrt(1 + (d / e) ** 2) - 1) for d in (0.1, -0.2, 0.3, 0.0)]
    assert float(charbonnier_tv(A)) == pytest.approx((rho[0] + rho[1]) / 2 + (rho[2] + rho[3]) / 2, rel=1e-5)
    small = A * 1e-3  # d << eps: rho(d) -> d^2 / 2, the quadratic smoothness of the Adam fit
    quadratic = 0.5 * ((small[1:] - small[:-1]).square().mean() + (small[:, 1:] - small[:, :-1]).square().mean())
    assert float(charbonnier_tv(small)) == pytest.approx(float(quadratic), rel=1e-3)
    assert float(charbonnier_tv(torch.tensor([0.2, 0.4, 0.6]))) == 0.0  # one colour: nothing to smooth


def test_the_reweighted_surrogate_has_the_gradient_of_the_tv_where_its_weights_were_taken():
    torch.manual_seed(0)
    A = torch.rand(6, 5, 3, dtype=torch.float64, requires_grad=True)
    (grad,) = torch.autograd.grad(charbonnier_tv(A), A)
    reg = _Regulariser(A.detach(), 0.7, reweight=True)
    assert torch.allclose(reg(A.detach()), 0.7 * grad, rtol=1e-9, atol=1e-12)
    # its diagonal is the surrogate's: the product with a unit texel vector, read at that texel
    e = torch.zeros(6, 5, 3, dtype=torch.float64)
    e[2, 3, 1] = 1.0
    assert float(reg(e)[2, 3, 1]) == pytest.approx(float(reg.diagonal(e)[2, 3, 1]), rel=1e-12)


def test_a_checker_texture_solved_in_two_rounds(one_thread):
    scene = _rectangle(ir.Diffuse(0.5))
    res = fit(scene, _targets(), ["albedo_texture"], FitSettings(iterations=24, spp=8, texture_size=8,
                                                                 solver="linear", smoothness=1e-4))
    tex = scene.objects[0].material.albedo
    assert tex.shape == (8, 8, 3) and not tex.requires_grad
    inner = (slice(1, 7), slice(1, 7))  # the border texels are seen blended with their wrapped neighbours
    err = float((tex[inner] - _checker()[inner]).abs().mean())
    assert err < 0.01, err
    assert res.iterations == 24 and [h["round"] for h in res.history] == [0, 1, 2]  # two rounds and the result
    assert res.history[-1]["terms"]["l2"] < 0.01 * res.history[0]["terms"]["l2"]


def test_one_albedo_solved_linearly(one_thread):
    truth = torch.tensor([0.7, 0.45, 0.25])
    with torch.no_grad():
        target = ir.render(_rectangle(ir.Diffuse(truth)), spp=16, seed=3)
    scene = _rectangle(ir.Diffuse(0.5))
    fit(scene, target, ["albedo"], FitSettings(iterations=6, spp=4, solver="linear"))
    assert torch.allclose(scene.objects[0].material.albedo, truth, atol=5e-3), scene.objects[0].material.albedo


def test_a_resumed_linear_fit_ends_where_the_uninterrupted_one_does(tmp_path, one_thread):
    settings = FitSettings(iterations=30, spp=2, texture_size=8, solver="linear", smoothness=1e-4)

    def run(out, interrupt_at=None):
        scene = _rectangle(ir.Diffuse(0.5))

        def stop(k, sc):
            if k == interrupt_at:
                raise KeyboardInterrupt

        res = fit(scene, _targets(16), ["albedo_texture"], settings, out=out,
                  resume=out is not None and interrupt_at is None, on_checkpoint=stop)
        return scene.objects[0].material.albedo, res

    whole, _ = run(None)
    with pytest.raises(FitInterrupted) as stop:
        run(tmp_path, interrupt_at=12)
    assert stop.value.result.interrupted and stop.value.result.iterations == 12
    resumed, res = run(tmp_path)
    assert res.iterations == 30 and [h["round"] for h in res.history] == [0, 1, 2, 3]
    assert torch.allclose(whole, resumed, atol=1e-6), (whole - resumed).abs().max()


@pytest.mark.parametrize("unknowns, settings, match", [
    (["sun"], {}, "solver 'linear' fits one of"),
    (["albedo_texture", "environment"], {}, "solver 'linear' fits one of"),
    (["albedo"], {"loss": "l1"}, "solves the least-squares problem of the l2 loss"),
    (["albedo"], {"ssim": 0.1}, "solves the least-squares problem of the l2 loss"),
    (["albedo"], {"solver": "newton"}, "solver: expected one of"),
])
def test_what_the_linear_solver_cannot_fit_is_refused(unknowns, settings, match):
    scene = _rectangle(ir.Diffuse(0.5))
    with pytest.raises(ValueError, match=match):
        fit(scene, torch.zeros(2, 40, 40, 3), unknowns, FitSettings(**{"solver": "linear", **settings}))
