"""The renderer: CPU kernel vs the PyTorch reference, the reference vs finite differences
and closed forms, and the handling of non-finite input."""
from __future__ import annotations

import math

import pytest
import torch

from gassidy_core.camera import Intrinsics
from gassidy_core.geometry import se3_exp
from gassidy_core.render import RenderSettings, render, resolve_backend
from gassidy_core.render import cpu as cpu_ext
from gassidy_core.render import gsplat_backend

needs_cpu_kernel = pytest.mark.skipif(
    not cpu_ext.available(), reason="the C++ CPU rasterizer could not be built here (no compiler?)"
)

INTR = Intrinsics(fx=60.0, fy=62.0, cx=31.5, cy=24.2, width=64, height=48)


def random_scene(n: int, seed: int, *, aniso: float = 0.5, log_scale: float = -2.5, opacity_mean: float = 0.0,
                 depth: float = 3.0, spread=(1.0, 0.8, 0.5), dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    means = torch.randn(n, 3, generator=g) * torch.tensor(spread) + torch.tensor([0.0, 0.0, depth])
    quats = torch.randn(n, 4, generator=g)
    log_scales = log_scale + aniso * torch.randn(n, 3, generator=g)
    colors = torch.rand(n, 3, generator=g)
    opacity_logits = opacity_mean + torch.randn(n, generator=g)
    return [t.to(dtype) for t in (means, quats, log_scales, colors, opacity_logits)]


def pose(tx=0.1, ty=-0.05, tz=0.2, rot=(0.02, -0.03, 0.01), dtype=torch.float32):
    xi = torch.tensor([tx, ty, tz, *rot], dtype=torch.float64)
    return se3_exp(xi).to(dtype)


SCENES = {
    "isotropic": dict(aniso=0.0),
    "anisotropic": dict(aniso=0.8),
    "dense_overlapping": dict(spread=(0.3, 0.3, 0.3), opacity_mean=1.5),
    "behind_and_beside_camera": dict(spread=(3.0, 3.0, 3.0), depth=0.5),
    "tiny_scales": dict(log_scale=-7.0),
    "huge_scales": dict(log_scale=0.5, aniso=0.3),
}


def threshold_margin(params, viewmat, intr=INTR) -> float:
    """Smallest relative distance, over all (pixel, Gaussian) pairs, of the alpha to the
    1/255 threshold and the 0.99 clamp, and of the transmittance to the 1e-4 stop (float64).

    The render is discontinuous there, so two float32 implementations may legitimately
    disagree on a pair closer than float32 rounding; the comparisons below use scenes
    whose margin is well above that."""
    from gassidy_core.render.model import ALPHA_MAX, ALPHA_MIN, TRANSMITTANCE_MIN
    from gassidy_core.render.reference import project

    m, q, s, _, o = [p.double() for p in params]
    mean2d, cov2d, z, valid = project(m, q, s, viewmat.double(), intr, RenderSettings())
    conic = torch.linalg.inv(cov2d[valid])
    order = torch.argsort(z[valid])
    ys, xs = torch.meshgrid(torch.arange(intr.height), torch.arange(intr.width), indexing="ij")
    d = torch.stack([xs, ys], -1).reshape(-1, 1, 2).double() - mean2d[valid][order][None]
    power = -0.5 * torch.einsum("pni,nij,pnj->pn", d, conic[order], d)
    raw = torch.sigmoid(o[valid][order]) * torch.exp(power)
    margin = min(((raw - ALPHA_MIN).abs() / ALPHA_MIN).min().item(), ((raw - ALPHA_MAX).abs() / ALPHA_MAX).min().item())
    alpha = torch.where(raw >= ALPHA_MIN, raw.clamp(max=ALPHA_MAX), torch.zeros_like(raw))
    T = torch.cumprod(1 - alpha, 1)
    return min(margin, ((T - TRANSMITTANCE_MIN).abs() / TRANSMITTANCE_MIN).min().item())


def _render_both(params, viewmat, intr=INTR, background=(0.2, 0.5, 0.1), no_gradient=None):
    """The CPU kernel (float32) and the reference in float64: the gradients' truth, so the
    comparison measures the kernel's error, not the reference's float32 rounding.
    no_gradient: [H, W] bool, pixels the loss does not read (their upstream gradients 0)."""
    out = {}
    grads = {}
    weights = torch.Generator().manual_seed(99)
    wc = torch.rand(intr.height, intr.width, 3, generator=weights, dtype=torch.float64)
    wd = torch.rand(intr.height, intr.width, generator=weights, dtype=torch.float64)
    wa = torch.rand(intr.height, intr.width, generator=weights, dtype=torch.float64)
    if no_gradient is not None:
        wc[no_gradient], wd[no_gradient], wa[no_gradient] = 0.0, 0.0, 0.0
    for backend, dtype in (("cpu", torch.float32), ("reference", torch.float64)):
        leaves = [p.to(dtype).clone().requires_grad_(True) for p in params]
        leaves.append(viewmat.to(dtype).clone().requires_grad_(True))
        o = render(*leaves, intr, RenderSettings(backend=backend, background=background))
        loss = (o.color * wc.to(dtype)).sum() + (o.depth * o.alpha * wd.to(dtype)).sum() + (o.alpha * wa.to(dtype)).sum()
        loss.backward()
        out[backend] = o
        grads[backend] = [leaf.grad.double() for leaf in leaves]
    return out, grads


def assert_images_close(cpu, ref):
    torch.testing.assert_close(cpu.color.double(), ref.color, atol=1e-5, rtol=0)
    torch.testing.assert_close(cpu.alpha.double(), ref.alpha, atol=1e-5, rtol=0)
    torch.testing.assert_close(cpu.depth.double(), ref.depth, atol=1e-5, rtol=1e-5)
    assert torch.equal(cpu.visible_counts, ref.visible_counts)


def assert_grads_close(g_cpu_list, g_ref_list, skip=()):
    labels = ["means", "quats", "log_scales", "colors", "opacity", "viewmat"]
    for label, g_cpu, g_ref in zip(labels, g_cpu_list, g_ref_list):
        if label in skip:
            continue
        assert g_ref.norm() > 0, label
        rel = ((g_cpu - g_ref).norm() / g_ref.norm()).item()
        assert rel < 1e-4, f"{label}: relative gradient error {rel:.2e}"


# Fixed seeds (never hash(): Python randomises string hashes per process), each checked
# by the test to keep every pixel away from the render's discontinuities.
SCENE_SEEDS = {name: 100 for name in SCENES}


@needs_cpu_kernel
@pytest.mark.parametrize("name", sorted(SCENES))
def test_cpu_kernel_matches_reference(name):
    params = random_scene(250, seed=SCENE_SEEDS[name], **SCENES[name])
    viewmat = pose()
    assert threshold_margin(params, viewmat) > 1e-5, "scene lies on a render discontinuity: pick another seed"
    out, grads = _render_both(params, viewmat)
    assert out["cpu"].backend == "cpu" and out["reference"].backend == "reference"
    assert_images_close(out["cpu"], out["reference"])
    if name == "isotropic":
        # Equal scales: the covariance does not depend on the rotation, so the true
        # quaternion gradient is 0 and the kernel's must be float32 noise only.
        assert grads["cpu"][1].norm() < 1e-5 * grads["reference"][0].norm()
        assert grads["reference"][1].norm() < 1e-9 * grads["reference"][0].norm()
    assert_grads_close(grads["cpu"], grads["reference"], skip=("quats",) if name == "isotropic" else ())


def _partly_read_image(intr=INTR) -> torch.Tensor:
    """[H, W] bool, the pixels the loss does not read (the tracker's object pixels, whose
    rows the backward skips): a whole row of 16x16 tiles, some pixel rows of the others
    (tiles where the skipping walk runs), and 30 % of the pixels elsewhere."""
    mask = torch.rand(intr.height, intr.width, generator=torch.Generator().manual_seed(5)) < 0.3
    mask[16:32] = True
    mask[36:42] = True
    mask[:6, :32] = True
    mask[10:12, 16:] = True
    return mask


@needs_cpu_kernel
@pytest.mark.parametrize("name", ["anisotropic", "dense_overlapping"])
def test_cpu_kernel_gradients_match_reference_where_part_of_the_image_is_not_read(name):
    params = random_scene(250, seed=SCENE_SEEDS[name], **SCENES[name])
    viewmat = pose()
    assert threshold_margin(params, viewmat) > 1e-5
    _, grads = _render_both(params, viewmat, no_gradient=_partly_read_image())
    assert_grads_close(grads["cpu"], grads["reference"])
    # and it is not the full image's gradient
    _, full = _render_both(params, viewmat)
    assert not torch.allclose(grads["cpu"][5], full["cpu"][5], rtol=1e-2)


@needs_cpu_kernel
def test_pose_only_gradient_where_part_of_the_image_is_not_read_matches_reference():
    from gassidy_core.render.cpu_backend import PoseOnlyRender

    params = random_scene(250, seed=SCENE_SEEDS["dense_overlapping"], **SCENES["dense_overlapping"])
    viewmat = pose()
    no_gradient = _partly_read_image()
    _, grads = _render_both(params, viewmat, background=(0.0, 0.0, 0.0), no_gradient=no_gradient)
    weights = torch.Generator().manual_seed(99)
    wc, wd, wa = (torch.rand(*shape, generator=weights, dtype=torch.float64).float()
                  for shape in ((INTR.height, INTR.width, 3), (INTR.height, INTR.width), (INTR.height, INTR.width)))
    wc[no_gradient], wd[no_gradient], wa[no_gradient] = 0.0, 0.0, 0.0
    view = PoseOnlyRender(tuple(p.contiguous() for p in params), viewmat, INTR, RenderSettings())
    # loss = sum(color * wc) + sum(depth_acc * wd) + sum(alpha * wa): depth * alpha is depth_acc
    g_view = view.viewmat_gradient(wc.contiguous(), wd.contiguous(), wa.contiguous())
    ref = grads["reference"][5]
    assert ((g_view.double() - ref).norm() / ref.norm()).item() < 1e-4


def test_threshold_margin_detects_a_pixel_on_the_alpha_threshold():
    # One Gaussian whose alpha at pixel (40, 24) is 1/255: the precondition above must
    # see it (the two backends may then disagree on that pixel, legitimately).
    # On the optical axis the projected variance is exactly (f s / z)^2 + 0.3; the principal
    # point is placed so that pixel 40 lies where the alpha falls to 1/255.
    z, s, op = 2.0, 0.1, 0.5
    var = (50.0 * s / z) ** 2 + 0.3
    du = math.sqrt(2 * var * math.log(255 * op))  # op * exp(-du^2 / (2 var)) = 1/255
    intr = Intrinsics(fx=50.0, fy=50.0, cx=40.0 - du, cy=24.0, width=64, height=48)
    params = [torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0, 0, 0]]), torch.full((1, 3), math.log(s)),
              torch.ones(1, 3), torch.tensor([0.0])]
    assert threshold_margin(params, torch.eye(4), intr) < 1e-6


@needs_cpu_kernel
def test_cpu_kernel_non_square_image_and_partial_tiles():
    # 37 x 23 leaves partial tiles on both edges.
    intr = Intrinsics(fx=40.0, fy=41.0, cx=18.3, cy=11.1, width=37, height=23)
    params = random_scene(150, seed=5, aniso=0.6)
    assert threshold_margin(params, pose(), intr) > 1e-5
    out, grads = _render_both(params, pose(), intr=intr)
    assert_images_close(out["cpu"], out["reference"])
    assert_grads_close(grads["cpu"], grads["reference"])


@needs_cpu_kernel
def test_cpu_kernel_early_termination_matches_reference():
    # Many nearly opaque layers: most pixels stop compositing after a few Gaussians.
    params = random_scene(300, seed=4, spread=(0.2, 0.2, 1.0), opacity_mean=4.0, log_scale=-1.5)
    assert threshold_margin(params, torch.eye(4)) > 1e-5
    out, grads = _render_both(params, torch.eye(4))
    assert (out["reference"].alpha > 0.999).double().mean() > 0.3  # the scene really is opaque
    assert_images_close(out["cpu"], out["reference"])
    assert_grads_close(grads["cpu"], grads["reference"])


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_zero_gaussians_render_background(backend):
    if backend == "cpu" and not cpu_ext.available():
        pytest.skip("the C++ CPU rasterizer could not be built here")
    empty = [torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0, 3), torch.zeros(0)]
    o = render(*empty, torch.eye(4), INTR, RenderSettings(backend=backend, background=(0.1, 0.2, 0.3)))
    assert o.color.shape == (48, 64, 3)
    torch.testing.assert_close(o.color, torch.tensor([0.1, 0.2, 0.3]).expand(48, 64, 3))
    assert o.alpha.abs().max() == 0 and o.depth.abs().max() == 0
    assert o.visible_counts.shape == (0,)


@needs_cpu_kernel
def test_pose_only_gradient_matches_reference():
    """Tracking: map tensors without gradients, a tangent-space update on the pose."""
    params = random_scene(200, seed=11, aniso=0.6)
    T0 = pose()
    grads = {}
    for backend in ("cpu", "reference"):
        xi = torch.zeros(6, requires_grad=True)
        viewmat = se3_exp(xi) @ T0
        o = render(*params, viewmat, INTR, RenderSettings(backend=backend))
        target = torch.full_like(o.color, 0.3)
        (o.color - target).abs().mean().backward()
        grads[backend] = xi.grad
    assert grads["reference"].norm() > 0
    assert ((grads["cpu"] - grads["reference"]).norm() / grads["reference"].norm()).item() < 1e-4


@needs_cpu_kernel
@pytest.mark.parametrize("name", ["anisotropic", "behind_and_beside_camera", "tiny_scales"])
def test_pose_only_render_with_a_world_table_is_the_inline_render(name):
    """Tracking shares one view-independent table over its renders of a map; the images
    and counts are bit-for-bit those of the kernel computing it inline, the pose gradient
    the same to float32 rounding, rejected (non-finite) Gaussians included."""
    from gassidy_core.render.cpu_backend import PoseOnlyRender, world_table

    params = [p.contiguous() for p in random_scene(300, seed=5, **SCENES[name])]
    params[0][4, 2] = float("nan")
    params[1][8] = 0.0
    settings = RenderSettings(backend="cpu")
    views = [PoseOnlyRender(tuple(params), pose(), INTR, settings, world=w)
             for w in (None, world_table(tuple(params)))]
    g = torch.Generator().manual_seed(1)
    grads = (torch.randn(INTR.height, INTR.width, 3, generator=g), torch.randn(INTR.height, INTR.width, generator=g),
             torch.randn(INTR.height, INTR.width, generator=g))
    inline, shared = views
    assert inline.n_rejected == shared.n_rejected == 2
    assert int((inline.alpha > 0).sum()) > 50
    for a, b in ((inline.color, shared.color), (inline.depth_acc, shared.depth_acc), (inline.alpha, shared.alpha),
                 (inline.counts, shared.counts)):
        assert torch.equal(a, b)
    g_inline, g_shared = inline.viewmat_gradient(*grads), shared.viewmat_gradient(*grads)
    # The same arithmetic; the compiler may fuse multiply-adds differently in the two
    # loops, so the backward agrees to float32 rounding rather than to the bit.
    assert float(g_inline.abs().sum()) > 0
    torch.testing.assert_close(g_shared, g_inline, rtol=1e-5, atol=1e-5 * float(g_inline.abs().max()))


@needs_cpu_kernel
def test_kernel_calls_let_other_python_threads_run():
    """The kernel releases the GIL: tracking and the mapping thread each call it, and while
    one thread's kernel ran the other could not even start its own (the threads took
    turns and threaded mapping was slower than sequential on two cores)."""
    import threading
    import time

    from gassidy_core.render.cpu_backend import PoseOnlyRender

    intr = Intrinsics(fx=500.0, fy=500.0, cx=319.5, cy=239.5, width=640, height=480)
    params = tuple(p.contiguous() for p in random_scene(40000, seed=3, log_scale=-2.0, spread=(2.0, 1.5, 0.5)))
    settings = RenderSettings(backend="cpu")
    PoseOnlyRender(params, pose(), intr, settings)  # build / warm up
    window: list[tuple[float, float]] = []

    def render_in_thread():
        for _ in range(3):
            t0 = time.perf_counter()
            PoseOnlyRender(params, pose(), intr, settings)
            window.append((t0, time.perf_counter()))

    worker = threading.Thread(target=render_in_thread)
    ticks = []
    worker.start()
    while worker.is_alive():
        ticks.append(time.perf_counter())
    worker.join()
    inside = [sum(t0 + 2e-3 < t < t1 - 2e-3 for t in ticks) for t0, t1 in window if t1 - t0 > 10e-3]
    assert inside, f"no kernel call took over 10 ms: {window}"
    assert max(inside) > 100, f"the main thread ran {inside} Python steps during the kernel calls"


# ---------------------------------------------------------------------------------------
# The reference against finite differences and closed forms
# ---------------------------------------------------------------------------------------

def test_reference_gradients_match_finite_differences():
    intr = Intrinsics(fx=20.0, fy=21.0, cx=7.3, cy=5.6, width=16, height=12)
    # A few soft Gaussians: no pixel sits on the alpha threshold, the 0.99 clamp or the
    # transmittance stop, where the render is not differentiable.
    means = torch.tensor([[0.05, 0.02, 2.0], [-0.2, 0.1, 2.5], [0.25, -0.15, 3.0]], dtype=torch.float64)
    quats = torch.tensor([[0.9, 0.1, -0.2, 0.3], [0.7, -0.3, 0.2, 0.1], [1.0, 0.0, 0.3, -0.2]], dtype=torch.float64)
    log_scales = torch.log(torch.tensor([[0.2, 0.1, 0.15], [0.12, 0.25, 0.1], [0.3, 0.2, 0.25]], dtype=torch.float64))
    colors = torch.tensor([[0.9, 0.2, 0.1], [0.1, 0.8, 0.3], [0.2, 0.3, 0.9]], dtype=torch.float64)
    opacity_logits = torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)
    T0 = pose(dtype=torch.float64)
    settings = RenderSettings(backend="reference", background=(0.3, 0.2, 0.1))
    g = torch.Generator().manual_seed(0)
    wc = torch.rand(12, 16, 3, generator=g, dtype=torch.float64)
    wd = torch.rand(12, 16, generator=g, dtype=torch.float64)

    def loss(m, q, s, c, o, xi):
        out = render(m, q, s, c, o, se3_exp(xi) @ T0, intr, settings)
        return (out.color * wc).sum() + (out.depth * wd).sum() + out.alpha.sum()

    xi = torch.zeros(6, dtype=torch.float64)
    inputs = [t.clone().requires_grad_(True) for t in (means, quats, log_scales, colors, opacity_logits, xi)]
    assert torch.autograd.gradcheck(loss, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_single_gaussian_closed_form(backend):
    if backend == "cpu" and not cpu_ext.available():
        pytest.skip("the C++ CPU rasterizer could not be built here")
    # Centre projects exactly onto pixel (20, 10); isotropic scale s at depth z.
    intr = Intrinsics(fx=50.0, fy=50.0, cx=20.0, cy=10.0, width=40, height=24)
    z, s, logit = 2.0, 0.04, 0.4
    color = torch.tensor([[0.9, 0.4, 0.2]])
    bg = torch.tensor([0.1, 0.2, 0.3])
    o = render(torch.tensor([[0.0, 0.0, z]]), torch.tensor([[1.0, 0.0, 0.0, 0.0]]),
               torch.full((1, 3), math.log(s)), color, torch.tensor([logit]), torch.eye(4), intr,
               RenderSettings(backend=backend, background=tuple(bg.tolist())))
    op = 1.0 / (1.0 + math.exp(-logit))
    # At the centre the Gaussian is 1: alpha = opacity.
    torch.testing.assert_close(o.alpha[10, 20], torch.tensor(op), atol=1e-6, rtol=0)
    torch.testing.assert_close(o.color[10, 20], op * color[0] + (1 - op) * bg, atol=1e-6, rtol=0)
    torch.testing.assert_close(o.depth[10, 20], torch.tensor(z), atol=1e-5, rtol=0)
    # Off-centre: the projected variance of an isotropic Gaussian on the axis is
    # (f s / z)^2 plus the 0.3 px^2 dilation.
    var = (50.0 * s / z) ** 2 + 0.3
    for du, dv in ((1, 0), (0, 2), (1, 1)):
        expected = op * math.exp(-0.5 * (du * du + dv * dv) / var)
        torch.testing.assert_close(o.alpha[10 + dv, 20 + du], torch.tensor(expected), atol=1e-6, rtol=0)
    # Far away the alpha falls below 1/255 and nothing is drawn.
    assert o.alpha[0, 0] == 0
    assert int(o.visible_counts[0]) == int((o.alpha > 0).sum())


@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_two_layers_composite_front_to_back(backend):
    if backend == "cpu" and not cpu_ext.available():
        pytest.skip("the C++ CPU rasterizer could not be built here")
    intr = Intrinsics(fx=50.0, fy=50.0, cx=10.0, cy=10.0, width=21, height=21)
    # Listed back to front on purpose: the renderer must sort by depth.
    means = torch.tensor([[0.0, 0.0, 3.0], [0.0, 0.0, 2.0]])
    colors = torch.tensor([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])
    logits = torch.tensor([0.0, 1.0])
    o = render(means, torch.tensor([[1.0, 0, 0, 0]] * 2), torch.full((2, 3), math.log(0.2)), colors, logits,
               torch.eye(4), intr, RenderSettings(backend=backend))
    a_near, a_far = 1 / (1 + math.exp(-1.0)), 0.5
    expected = a_near * colors[1] + (1 - a_near) * a_far * colors[0]
    torch.testing.assert_close(o.color[10, 10], expected, atol=1e-6, rtol=0)
    expected_depth = (a_near * 2.0 + (1 - a_near) * a_far * 3.0) / (a_near + (1 - a_near) * a_far)
    torch.testing.assert_close(o.depth[10, 10], torch.tensor(expected_depth), atol=1e-5, rtol=0)


# ---------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("backend", ["cpu", "reference"])
def test_non_finite_gaussians_are_dropped_not_propagated(backend):
    if backend == "cpu" and not cpu_ext.available():
        pytest.skip("the C++ CPU rasterizer could not be built here")
    params = random_scene(60, seed=2, aniso=0.4)
    bad = [p.clone() for p in params]
    bad[0][3, 1] = float("nan")          # NaN mean
    bad[2][7, 0] = float("inf")          # inf scale
    bad[4][9] = float("nan")             # NaN opacity
    bad[1][11] = 0.0                     # zero quaternion
    settings = RenderSettings(backend=backend)
    leaves = [p.clone().requires_grad_(True) for p in bad]
    o = render(*leaves, pose(), INTR, settings)
    assert o.n_rejected == 4
    for img in (o.color, o.depth, o.alpha):
        assert torch.isfinite(img).all()
    keep = torch.ones(60, dtype=torch.bool)
    keep[[3, 7, 9, 11]] = False
    clean = render(*[p[keep] for p in params], pose(), INTR, settings)
    torch.testing.assert_close(o.color, clean.color, atol=1e-6, rtol=0)
    assert (o.visible_counts[~keep] == 0).all()
    assert torch.equal(o.visible_counts[keep], clean.visible_counts)
    o.color.sum().backward()
    for leaf in leaves:
        assert torch.isfinite(leaf.grad).all()
        assert (leaf.grad[~keep] == 0).all()


def test_non_finite_pose_is_rejected():
    params = random_scene(10, seed=0)
    viewmat = torch.eye(4)
    viewmat[0, 3] = float("nan")
    with pytest.raises(ValueError, match="pose"):
        render(*params, viewmat, INTR, RenderSettings(backend="reference"))


def test_wrong_shapes_are_rejected_with_the_name():
    params = random_scene(10, seed=0)
    params[2] = params[2][:, :2]
    with pytest.raises(ValueError, match="log_scales"):
        render(*params, torch.eye(4), INTR)


def test_auto_falls_back_to_reference_without_the_kernel(monkeypatch, caplog):
    def broken():
        raise RuntimeError("no C++ compiler found")

    monkeypatch.setattr(cpu_ext, "load_extension", broken)
    with caplog.at_level("WARNING", logger="gassidy.render"):
        assert resolve_backend("auto", torch.device("cpu")) == "reference"
    with pytest.raises(RuntimeError, match="compiler"):
        resolve_backend("cpu", torch.device("cpu"))


@needs_cpu_kernel
def test_auto_picks_the_cpu_kernel_on_cpu():
    assert resolve_backend("auto", torch.device("cpu")) == "cpu"


@pytest.mark.skipif(not gsplat_backend.available(), reason="gsplat backend needs CUDA and `pip install gsplat`")
def test_gsplat_matches_reference_on_cuda():
    params = random_scene(250, seed=7, aniso=0.6)
    viewmat = pose()
    ref = render(*params, viewmat, INTR, RenderSettings(backend="reference"))
    gpu = render(*[p.cuda() for p in params], viewmat.cuda(), INTR, RenderSettings(backend="gsplat"))
    assert gpu.backend == "gsplat"
    torch.testing.assert_close(gpu.color.cpu(), ref.color, atol=1e-4, rtol=0)
    torch.testing.assert_close(gpu.alpha.cpu(), ref.alpha, atol=1e-4, rtol=0)
    # gsplat reports footprints in view, a superset of the Gaussians that contributed.
    assert bool((gpu.visible.cpu() | ~ref.visible).all())
