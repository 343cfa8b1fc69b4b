"""The Gaussian renderer: kernel vs the pure-torch reference, gradcheck, optimisation sanity, bad input."""
import math

import numpy as np
import pytest
import torch

from onboard.geometry.se3 import make_pose, so3_exp
from onboard.geometry.camera import PinholeIntrinsics
from onboard.splat import GaussianMap, render

CAM = PinholeIntrinsics(60.0, 60.0, 23.5, 17.5, 48, 36)  # 3 x 3 tiles, the last ones partial
ODD_CAM = PinholeIntrinsics(60.0, 60.0, 22.0, 18.0, 45, 37)  # the last tiles 13 x 5 pixels


def _scene(n=6, seed=0, isotropic=False, dtype=torch.float64, opaque=False):
    g = torch.Generator().manual_seed(seed)
    means = torch.cat([(torch.rand(n, 2, generator=g, dtype=dtype) - 0.5) * 1.2,
                       2.0 + torch.rand(n, 1, generator=g, dtype=dtype)], dim=1)
    scales = 0.08 + 0.1 * torch.rand(n, 1 if isotropic else 3, generator=g, dtype=dtype)
    quats = torch.randn(n, 4, generator=g, dtype=dtype)
    colors = torch.rand(n, 3, generator=g, dtype=dtype)
    opacities = (0.95 if opaque else 0.3) + (0.0 if opaque else 0.5) * torch.rand(n, generator=g, dtype=dtype)
    return GaussianMap.create(means, scales, colors, opacities, quats=quats, isotropic=isotropic, dtype=dtype)


def _render_all(gm, backend, pose_delta=None, bg=(0.2, 0.3, 0.4), cam=CAM):
    out = render(gm, cam, torch.eye(4, dtype=gm.means.dtype), pose_delta=pose_delta, background=bg, backend=backend)
    return out.color, out.depth, out.silhouette


@pytest.mark.parametrize("isotropic,saturating,cam", [(False, False, CAM), (True, False, CAM), (False, True, CAM),
                                                      (False, True, ODD_CAM)])
def test_kernel_matches_reference_images_and_gradients(isotropic, saturating, cam):
    """Saturating: 80 opaque Gaussians, so that a quarter of the pixels stop early and tile blocks mix stopped
    pixels with live ones that Gaussians further back still reach (the kernels skip only blocks with none live).
    ODD_CAM: the last tiles partial in both directions, their right halves 5 pixels wide."""
    gm = _scene(80, seed=5, opaque=True) if saturating else _scene(12, isotropic=isotropic)
    w = [torch.rand(s, dtype=torch.float64) for s in [(cam.height, cam.width, 3), (cam.height, cam.width),
                                                       (cam.height, cam.width)]]
    results = {}
    for backend in ("reference", "cpu"):
        for p in gm.parameters().values():
            p.grad = None
        outs = _render_all(gm, backend, cam=cam)
        loss = sum((o * wi).sum() for o, wi in zip(outs, w))
        loss.backward()
        grads = [p.grad.clone() if p.grad is not None else torch.zeros_like(p) for p in gm.parameters().values()]
        results[backend] = ([o.detach() for o in outs], grads)
    if saturating:
        assert 0.2 < float((results["cpu"][0][2] > 1 - 1e-3).double().mean()) < 0.5
    for a, b in zip(results["reference"][0], results["cpu"][0]):
        torch.testing.assert_close(a, b, atol=1e-10, rtol=1e-9)
    for a, b in zip(results["reference"][1], results["cpu"][1]):
        torch.testing.assert_close(a, b, atol=1e-9, rtol=1e-7)


def _gradcheck_inputs(gm, names):
    return [getattr(gm, n) for n in names]


@pytest.mark.parametrize("isotropic,opaque", [(False, False), (True, False), (False, True)])
def test_gradcheck_every_input_through_the_cpu_kernel(isotropic, opaque):
    gm = _scene(5 if not opaque else 6, seed=3, isotropic=isotropic, opaque=opaque)
    if opaque:  # stack them on one line of sight: transmittance under 1e-4 stops the pixels early
        with torch.no_grad():
            gm.means[:, :2] = gm.means[:, :2] * 0.05
    names = ["means", "log_scales", "colors", "logit_opacities"] + ([] if isotropic else ["quats"])
    delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    w = [torch.rand(s, dtype=torch.float64, generator=torch.Generator().manual_seed(7)) for s in
         [(36, 48, 3), (36, 48), (36, 48)]]

    def f(*params):
        for name, p in zip(names, params[:-1]):
            setattr(gm, name, p)
        outs = _render_all(gm, "cpu", pose_delta=params[-1])
        return sum((o * wi).sum() for o, wi in zip(outs, w))

    inputs = [getattr(gm, n).detach().clone().requires_grad_(True) for n in names] + [delta]
    assert torch.autograd.gradcheck(f, inputs, eps=1e-6, atol=1e-5, rtol=1e-4)


def test_early_termination_fires_on_opaque_stacks():
    gm = _scene(6, seed=3, opaque=True)
    with torch.no_grad():
        gm.means[:, :2] = 0.0
    color, depth, sil = _render_all(gm, "cpu")
    left = 1 - sil[17, 23]  # transmittance left at the pixel under the stack
    # six Gaussians of opacity ~0.95 would leave ~1e-8; the pixel stopped before falling under 1e-4
    assert 1e-4 <= left < 1e-3
    for a, b in zip((color, depth, sil), _render_all(gm, "reference")):
        torch.testing.assert_close(a, b)


def test_empty_map_and_camera_behind_everything_render_the_background():
    gm = _scene(4)
    empty = gm.select(torch.zeros(4, dtype=torch.bool))
    for m, T in ((empty, torch.eye(4, dtype=torch.float64)),
                 (gm, torch.as_tensor(make_pose(so3_exp([0, math.pi, 0]), [0, 0, 0])))):
        out = render(m, CAM, T, background=(0.1, 0.2, 0.3))
        torch.testing.assert_close(out.color, torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64).expand(36, 48, 3))
        assert out.silhouette.abs().max() == 0 and out.depth.abs().max() == 0


def test_nan_attributes_and_bad_scales_are_clear_errors():
    gm = _scene(4)
    with torch.no_grad():
        gm.means[1, 0] = float("nan")
    with pytest.raises(ValueError, match="means holds 1 non-finite"):
        render(gm, CAM, torch.eye(4))
    with pytest.raises(ValueError, match="scales must be finite and > 0"):
        GaussianMap.create(torch.zeros(2, 3), torch.tensor([0.1, 0.0]), torch.zeros(2, 3), torch.full((2,), 0.5))
    with pytest.raises(ValueError, match="opacities"):
        GaussianMap.create(torch.zeros(1, 3), torch.tensor([0.1]), torch.zeros(1, 3), torch.tensor([1.0]))


def test_a_float32_tile_listing_more_gaussians_than_its_kernels_count_exactly_is_a_clear_error(monkeypatch):
    from onboard.splat import cpu_kernel

    gm = _scene(12, dtype=torch.float32)
    monkeypatch.setattr(cpu_kernel, "MAX_TILE_PAIRS_FLOAT32", 4)  # a stand-in for 2^24: 12 Gaussians in one tile
    with pytest.raises(ValueError, match="the float32 kernels take at most 3"):
        render(gm, CAM, torch.eye(4))
    monkeypatch.setattr(cpu_kernel, "MAX_TILE_PAIRS_FLOAT32", 2 ** 24)
    assert float(render(gm, CAM, torch.eye(4)).silhouette.detach().max()) > 0


def test_fitting_gaussians_to_a_rendered_target_raises_psnr():
    torch.manual_seed(0)
    target_map = _scene(30, seed=1, dtype=torch.float32)
    with torch.no_grad():
        target = _render_all(target_map, "cpu")[0]
    fit = _scene(30, seed=2, dtype=torch.float32)
    opt = fit.optimizer({"means": 0.01, "log_scales": 0.02, "quats": 0.02, "colors": 0.05, "logit_opacities": 0.05})
    psnr = []
    for _ in range(150):
        opt.zero_grad()
        color = _render_all(fit, "cpu")[0]
        loss = ((color - target) ** 2).mean()
        loss.backward()
        opt.step()
        psnr.append(float(-10 * torch.log10(loss.detach())))
    assert psnr[0] < 20 and psnr[-1] > 28, (psnr[0], psnr[-1])


def test_a_render_whose_colors_need_no_gradient_skips_them_and_keeps_every_other_gradient():
    """With the colors frozen the cpu backend's backward leaves out their sums (pose-only tracking): the pose's and
    the other attributes' gradients are those of the full backward, and the colors get none."""
    def gradients(freeze_colors):
        gm = _scene(12, seed=2)
        gm.colors.requires_grad_(not freeze_colors)
        delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
        color, depth, silhouette = _render_all(gm, "cpu", pose_delta=delta)
        w = torch.rand(36, 48, 3, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
        ((color * w).sum() + depth.sum() + silhouette.sum()).backward()
        return delta.grad, {name: p.grad for name, p in gm.parameters().items()}

    pose_full, full = gradients(False)
    pose_frozen, frozen = gradients(True)
    assert frozen["colors"] is None and full["colors"].abs().sum() > 0
    torch.testing.assert_close(pose_frozen, pose_full, atol=1e-12, rtol=1e-10)
    for name in ("means", "log_scales", "quats", "logit_opacities"):
        torch.testing.assert_close(frozen[name], full[name], atol=1e-12, rtol=1e-10)


def test_a_perturbed_pose_is_recovered_from_renders_of_a_fixed_map():
    gm = _scene(80, seed=4, dtype=torch.float64)
    cam = PinholeIntrinsics(120.0, 120.0, 47.5, 35.5, 96, 72)
    for p in gm.parameters().values():
        p.requires_grad_(False)
    with torch.no_grad():
        target = render(gm, cam, torch.eye(4, dtype=torch.float64), background=(0.2, 0.3, 0.4))
    truth = torch.tensor(make_pose(so3_exp(np.radians([1.2, -1.0, 1.0])), [0.03, -0.03, 0.03]))
    estimate = truth.clone()  # start 5 cm / 2 degrees off the camera that rendered the target
    delta = torch.zeros(6, dtype=torch.float64, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=2e-3)
    for step in range(300):
        opt.zero_grad()
        out = render(gm, cam, estimate, pose_delta=delta, background=(0.2, 0.3, 0.4))
        loss = (out.color - target.color).abs().mean() + 0.2 * (out.depth - target.depth).abs().mean()
        loss.backward()
        opt.step()
        if step % 50 == 49:  # fold the tangent step into the pose (as the tracker will)
            from onboard.splat.projection import se3_exp
            with torch.no_grad():
                estimate = estimate @ se3_exp(delta)
                delta.zero_()
            opt = torch.optim.Adam([delta], lr=1e-3)
    from onboard.splat.projection import se3_exp
    with torch.no_grad():
        final = estimate @ se3_exp(delta)
    err_t = float(final[:3, 3].norm())
    err_r = math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(final[:3, :3])) - 1) / 2))))
    assert err_t < 0.005 and err_r < 0.1, (err_t, err_r)


def _mapping_like_scene(n, width, height, dtype):
    """n anisotropic Gaussians filling the view at 2-12 m, each pixel covered tens of times (the benchmark's
    workload at a test's size)."""
    f = 0.8 * width
    cam = PinholeIntrinsics(f, f, width / 2 - 0.5, height / 2 - 0.5, width, height)
    g = torch.Generator().manual_seed(0)
    r = lambda *shape: torch.rand(*shape, generator=g, dtype=torch.float64)  # noqa: E731
    z = 2 + 10 * r(n)
    x, y = (r(n) - 0.5) * width / f * z * 1.1, (r(n) - 0.5) * height / f * z * 1.1
    scales = (0.004 + 0.006 * r(n, 3)) * z[:, None] * (20_000 / n) ** 0.5 * (width / 320)
    quats = torch.randn(n, 4, generator=g, dtype=torch.float64)
    return GaussianMap.create(torch.stack([x, y, z], 1), scales, r(n, 3), 0.2 + 0.7 * r(n), quats=quats,
                              dtype=dtype), cam


def test_float32_kernel_matches_the_float64_reference_on_a_mapping_sized_scene():
    """3000 Gaussians at 160x120, each pixel reached by tens of them, the float32 kernel with its polynomial
    exponential against the float64 reference: images and every gradient, pose included. Relative to the largest
    value, 99.9 % of the elements agree to 5e-5 (images) and 1e-3 (gradients); the rest may be pixels where
    float32 and float64 fall on two sides of a threshold (alpha 1/255, transmittance 1e-4), bounded by 5e-3.
    Measured: every element within 4e-6."""
    results = []
    for dtype, backend in ((torch.float32, "cpu"), (torch.float64, "reference")):
        gm, cam = _mapping_like_scene(3000, 160, 120, dtype)
        delta = torch.zeros(6, dtype=dtype, requires_grad=True)
        out = render(gm, cam, torch.eye(4, dtype=dtype), pose_delta=delta, background=(0.2, 0.3, 0.4), backend=backend)
        images = (out.color, out.depth, out.silhouette)
        g = torch.Generator().manual_seed(1)
        weights = [torch.rand(o.shape, generator=g, dtype=torch.float64).to(dtype) for o in images]
        sum((o * w).sum() for o, w in zip(images, weights)).backward()
        results.append([o.detach().double() for o in images]
                       + [p.grad.double() for p in gm.parameters().values()] + [delta.grad.double()])
    names = ["color", "depth", "silhouette", *gm.parameters().keys(), "pose"]
    for i, (name, kernel, reference) in enumerate(zip(names, *results)):
        scale = float(reference.abs().max())
        error = (kernel - reference).abs().flatten() / scale
        assert scale > 0 and float(error.max()) <= 5e-3, (name, float(error.max()))
        if error.numel() >= 1000:  # the pose's 6 numbers: the bound above
            assert float(error.quantile(0.999)) <= (5e-5 if i < 3 else 1e-3), (name, float(error.quantile(0.999)))
