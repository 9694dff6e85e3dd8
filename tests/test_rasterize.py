"""The Gaussian rasterisation twins: torch rasteriser, numpy reference and numba splatter.

All three are checked against each other at float32 (1e-4 per channel) and against a brute-force
float64 per-pixel evaluation of the Inria 3DGS rasteriser's conventions (the one the paper's
authors trained with) written independently here (full matrices, Inria's getRect with C
truncation, a plain per-pixel front-to-back loop).
"""
import copy
import importlib.util
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from dwg.runtime.cameras import spherical_camera
from dwg.runtime.splat import SplatInputError, splat, splat_reference
from dwg.train.render import RasterizeError, rasterize

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("bench_splat", ROOT / "benchmarks" / "splat.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)


# ------------------------------------------------------------------ independent float64 oracle
def _sh_basis(d, degree):
    """Real SH basis values (Inria's order and signs) at unit direction d, as a list."""
    x, y, z = d
    out = [0.28209479177387814]
    if degree >= 1:
        c1 = 0.4886025119029199
        out += [-c1 * y, c1 * z, -c1 * x]
    if degree >= 2:
        out += [1.0925484305920792 * x * y, -1.0925484305920792 * y * z,
                0.31539156525252005 * (2 * z * z - x * x - y * y), -1.0925484305920792 * x * z,
                0.5462742152960396 * (x * x - y * y)]
    if degree >= 3:
        out += [-0.5900435899266435 * y * (3 * x * x - y * y), 2.890611442640554 * x * y * z,
                -0.4570457994644658 * y * (4 * z * z - x * x - y * y),
                0.3731763325901154 * z * (2 * z * z - 3 * x * x - 3 * y * y),
                -0.4570457994644658 * x * (4 * z * z - x * x - y * y),
                1.445305721320277 * z * (x * x - y * y), -0.5900435899266435 * x * (x * x - 3 * y * y)]
    return np.array(out)


def brute_force(means, quats, scales, opacities, colors, viewmat, K, W, H, background=None,
                sh_degree=None):
    """(rgb (H, W, 3), alpha (H, W), depth (H, W), radii (N,)) in float64, one pixel at a time."""
    f = lambda a: np.asarray(a, np.float64)  # noqa: E731
    means, quats, scales, opacities, colors, viewmat, K = map(f, (means, quats, scales, opacities, colors,
                                                                 viewmat, K))
    bg = np.zeros(3) if background is None else f(background)
    Rw, tw = viewmat[:3, :3], viewmat[:3, 3]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    limx, limy = 1.3 * W / (2 * fx), 1.3 * H / (2 * fy)
    centre = -Rw.T @ tw
    splats, radii = [], np.zeros(len(means), int)
    for g in range(len(means)):
        pc = Rw @ means[g] + tw
        z = pc[2]
        if z <= 0.2:
            continue
        n = np.linalg.norm(quats[g])
        w, x, y, q3 = quats[g] / n if n > 0 else (1.0, 0.0, 0.0, 0.0)
        Rq = np.array([[w * w + x * x - y * y - q3 * q3, 2 * (x * y - w * q3), 2 * (x * q3 + w * y)],
                       [2 * (x * y + w * q3), w * w - x * x + y * y - q3 * q3, 2 * (y * q3 - w * x)],
                       [2 * (x * q3 - w * y), 2 * (y * q3 + w * x), w * w - x * x - y * y + q3 * q3]])
        sigma = Rq @ np.diag(scales[g] ** 2) @ Rq.T
        xz, yz = np.clip(pc[0] / z, -limx, limx), np.clip(pc[1] / z, -limy, limy)
        J = np.array([[fx / z, 0, -fx * xz / z], [0, fy / z, -fy * yz / z]])
        cov = J @ Rw @ sigma @ Rw.T @ J.T + 0.3 * np.eye(2)
        det = np.linalg.det(cov)
        if det <= 0:
            continue
        mid = 0.5 * (cov[0, 0] + cov[1, 1])
        r = math.ceil(3 * math.sqrt(mid + math.sqrt(max(0.1, mid * mid - det))))
        mu = np.array([fx * pc[0] / z + cx, fy * pc[1] / z + cy])
        p = mu - 0.5  # Inria's pixel grid, then its getRect with C's int() truncation
        gx, gy = (W + 15) // 16, (H + 15) // 16
        rect = (min(gx, max(0, int((p[0] - r) / 16))), min(gy, max(0, int((p[1] - r) / 16))),
                min(gx, max(0, int((p[0] + r + 15) / 16))), min(gy, max(0, int((p[1] + r + 15) / 16))))
        if (rect[2] - rect[0]) * (rect[3] - rect[1]) == 0:
            continue
        radii[g] = r
        if colors.ndim == 3:
            deg = sh_degree if sh_degree is not None else int(math.isqrt(colors.shape[1])) - 1
            d = means[g] - centre
            basis = _sh_basis(d / np.linalg.norm(d), deg)
            col = np.maximum(basis @ colors[g, :len(basis)] + 0.5, 0)
        else:
            col = colors[g]
        splats.append((z, g, mu, np.linalg.inv(cov), opacities[g], col, rect))
    splats.sort(key=lambda s: (s[0], s[1]))
    rgb, alpha, depth = np.zeros((H, W, 3)), np.zeros((H, W)), np.zeros((H, W))
    for i in range(H):
        for j in range(W):
            T, C, D = 1.0, np.zeros(3), 0.0
            for z, _, mu, inv, o, col, rect in splats:
                if not (rect[0] <= j // 16 < rect[2] and rect[1] <= i // 16 < rect[3]):
                    continue
                d = np.array([j + 0.5, i + 0.5]) - mu
                a = min(0.99, o * math.exp(-0.5 * d @ inv @ d))
                if a < 1 / 255:
                    continue
                if T * (1 - a) < 1e-4:
                    break
                C += col * a * T
                D += z * a * T
                T *= 1 - a
            rgb[i, j], alpha[i, j], depth[i, j] = C + T * bg, 1 - T, D
    return rgb, alpha, depth, radii


# ------------------------------------------------------------------ scenes
def random_scene(n, cam, seed, sh_degree=None):
    """Gaussians in camera space: mixed sizes, anisotropic, partly off screen, some behind."""
    rng = np.random.default_rng(seed)
    z = rng.uniform(0.5, 4.0, n)
    z[: n // 10] = rng.uniform(-1.0, 0.25, n // 10)  # behind the camera or inside the near plane
    fov_x = cam.width / (2 * cam.K[0, 0])
    fov_y = cam.height / (2 * cam.K[1, 1])
    x = rng.uniform(-1.4, 1.4, n) * fov_x * np.abs(z)  # a band beyond the edges
    y = rng.uniform(-1.4, 1.4, n) * fov_y * np.abs(z)
    pc = np.stack([x, y, z], 1)
    R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
    means = (pc - t) @ R  # camera -> world
    quats = rng.normal(size=(n, 4)) * rng.uniform(0.5, 2.0, (n, 1))  # unnormalised
    scales = np.exp(rng.uniform(np.log(0.003), np.log(0.25), (n, 3)))
    scales[: n // 8, 0] = 1e-5  # flat splats
    opac = rng.uniform(0.05, 1.0, n)
    if sh_degree is None:
        colors = rng.uniform(0, 1, (n, 3))
    else:
        colors = rng.normal(0, 0.4, (n, (sh_degree + 1) ** 2, 3))
    return [a.astype(np.float32) for a in (means, quats, scales, opac, colors)]


def run_all(scene, cam, background=None, sh_degree=None, chunk_elems=1 << 22):
    """(torch, reference, fast) results as dicts of float64 numpy arrays."""
    W, H = cam.width, cam.height
    out = rasterize(*[torch.from_numpy(a) for a in scene], cam.viewmat, cam.K, W, H,
                    background=None if background is None else torch.tensor(background, dtype=torch.float32),
                    sh_degree=sh_degree, backend="torch", chunk_elems=chunk_elems)
    res = [{"rgb": out["rgb"].numpy(), "alpha": out["alpha"].numpy(), "depth": out["depth"].numpy(),
            "radii": out["radii"].numpy()}]
    for fn in (splat_reference, splat):
        img, dep = fn(*scene, cam.viewmat, cam.K, W, H, background=background, sh_degree=sh_degree,
                      return_depth=True)
        assert img.dtype == np.float32 and img.shape == (H, W, 4) and dep.shape == (H, W)
        res.append({"rgb": img[..., :3], "alpha": img[..., 3], "depth": dep})
    return [{k: v.astype(np.float64) for k, v in r.items()} for r in res]


def assert_close(a, b, tol=1e-4, what=""):
    for k in ("rgb", "alpha", "depth"):
        err = np.abs(a[k] - b[k]).max()
        assert err <= tol, f"{what} {k}: max |diff| {err:.3g} > {tol}"


CAM = spherical_camera(2.4, 30.0, 80.0, 55.0, width=53, height=37)  # edges off the 16 grid


@pytest.mark.parametrize("sh_degree", [None, 0, 1, 3])
def test_twins_match_brute_force_on_random_scenes(sh_degree):
    scene = random_scene(120, CAM, seed=1 + (sh_degree or 0), sh_degree=sh_degree)
    bg = np.array([0.2, 0.5, 0.9])
    rgb, alpha, depth, radii = brute_force(*scene, CAM.viewmat, CAM.K, CAM.width, CAM.height, bg, sh_degree)
    brute = {"rgb": rgb, "alpha": alpha, "depth": depth}
    assert 0.15 < alpha.mean() < 0.999 and (radii == 0).sum() >= 12  # a real scene with culled splats
    torch_r, ref, fast = run_all(scene, CAM, background=bg, sh_degree=sh_degree)
    np.testing.assert_array_equal(torch_r["radii"], radii)
    for name, r in (("torch", torch_r), ("reference", ref), ("fast", fast)):
        assert_close(r, brute, what=name)


def test_twins_agree_on_a_larger_random_scene():
    cam = spherical_camera(2.4, -40.0, 70.0, 55.0, width=150, height=110)
    scene = random_scene(600, cam, seed=7, sh_degree=2)
    torch_r, ref, fast = run_all(scene, cam, background=np.array([1.0, 1.0, 1.0]))
    assert 0.5 < ref["alpha"].mean() and (ref["alpha"] < 0.9).mean() > 0.001
    assert_close(torch_r, ref, what="torch vs reference")
    assert_close(fast, ref, what="fast vs reference")


def test_twins_agree_on_a_body_surface():
    """Dense small splats on an ellipsoid-union body: deep tile lists, early stops everywhere."""
    cam = spherical_camera(2.4, 20.0, 85.0, 55.0, width=160, height=160)
    scene = bench.avatar_scene(30_000, seed=3, sh_degree=1)
    torch_r, ref, fast = run_all(scene, cam)
    assert (ref["alpha"] > 0.999).mean() > 0.1  # saturated pixels: the T stop is exercised
    assert_close(torch_r, ref, what="torch vs reference")
    assert_close(fast, ref, what="fast vs reference")


def test_torch_chunking_does_not_change_the_image():
    scene = random_scene(400, CAM, seed=11)
    big = run_all(scene, CAM)[0]
    small = run_all(scene, CAM, chunk_elems=700)[0]  # one tile per chunk, cut into pixel slices
    assert_close(small, big, tol=1e-6, what="chunked")


# ------------------------------------------------------------------ gradients
def _grad_scene(seed=0):
    """Five splats well inside a 20x18 image, opacities away from the 0.99 clamp."""
    cam = spherical_camera(2.0, 10.0, 85.0, 40.0, width=20, height=18)
    rng = np.random.default_rng(seed)
    pc = np.stack([rng.uniform(-0.15, 0.15, 5), rng.uniform(-0.12, 0.12, 5), 2.0 + np.arange(5) * 0.07], 1)
    R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
    d = lambda a: torch.tensor(a, dtype=torch.float64, requires_grad=True)  # noqa: E731
    return cam, dict(means=d((pc - t) @ R), quats=d(rng.normal(size=(5, 4))),
                     scales=d(rng.uniform(0.02, 0.06, (5, 3))), opacities=d(rng.uniform(0.4, 0.85, 5)),
                     colors=d(rng.uniform(0.1, 0.9, (5, 3))), sh=d(rng.normal(0, 0.3, (5, 4, 3))))


@pytest.mark.parametrize("wrt", ["means", "quats", "scales", "opacities", "colors", "sh"])
def test_gradcheck(wrt):
    cam, p = _grad_scene()
    names = ["means", "quats", "scales", "opacities", "colors" if wrt != "sh" else "sh"]
    bg = torch.tensor([0.3, 0.1, 0.6], dtype=torch.float64)

    def f(x):
        args = [x if n == wrt else p[n].detach() for n in names]
        out = rasterize(*args, cam.viewmat, cam.K, cam.width, cam.height, background=bg, backend="torch")
        return out["rgb"], out["alpha"], out["depth"]

    # The image really depends on the input (not a vacuous check).
    g = torch.autograd.grad(sum(o.sum() for o in f(p[wrt])), p[wrt])[0]
    assert g.abs().max() > 1e-3
    # fast_mode compares u^T J v for random u, v: one backward instead of one per output pixel.
    assert torch.autograd.gradcheck(f, (p[wrt],), eps=1e-6, atol=1e-5, rtol=1e-3, fast_mode=True)


def test_adam_fits_a_target_image():
    cam = spherical_camera(2.4, 0.0, 90.0, 55.0, width=32, height=32)
    target_scene = random_scene(40, cam, seed=5)
    target = torch.from_numpy(splat_reference(*target_scene, cam.viewmat, cam.K, 32, 32)[..., :3])
    rng = np.random.default_rng(6)
    init = [a.copy() for a in target_scene]
    init[0] = init[0] + rng.normal(0, 0.03, init[0].shape).astype(np.float32)
    init[4] = rng.uniform(0, 1, init[4].shape).astype(np.float32)
    params = [torch.tensor(a, requires_grad=True) for a in init]
    opt = torch.optim.Adam(params, lr=0.01)
    losses = []
    for _ in range(25):
        opt.zero_grad()
        out = rasterize(*params, cam.viewmat, cam.K, 32, 32)
        loss = ((out["rgb"] - target) ** 2).mean()
        loss.backward()
        opt.step()
        with torch.no_grad():
            params[3].clamp_(0, 1)
            params[2].clamp_(min=1e-5)
        losses.append(loss.item())
    assert losses[-1] < 0.5 * losses[0]


# ------------------------------------------------------------------ edge cases
def _one(mean_cam, scale, opacity=0.8, cam=CAM):
    R, t = cam.viewmat[:3, :3], cam.viewmat[:3, 3]
    return [np.array(a, np.float32) for a in (((np.array([mean_cam]) - t) @ R), [[1.0, 0.2, -0.3, 0.1]],
                                              [scale], [opacity], [[0.9, 0.4, 0.1]])]


def test_empty_scene_and_zero_opacity_give_the_background():
    bg = np.array([0.1, 0.2, 0.3])
    empty = [np.zeros((0, 3)), np.zeros((0, 4)), np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3))]
    scene = random_scene(50, CAM, seed=2)
    scene[3][:] = 0.0
    for sc in (empty, [a.astype(np.float32) for a in scene]):
        for r in run_all(sc, CAM, background=bg):
            np.testing.assert_array_equal(r["rgb"], np.broadcast_to(bg.astype(np.float32), r["rgb"].shape))
            assert not r["alpha"].any() and not r["depth"].any()


@pytest.mark.parametrize("scale", [[0.0, 0.0, 0.0], [1e-9, 0.05, 0.05], [50.0, 80.0, 30.0]])
def test_degenerate_and_huge_scales(scale):
    scene = _one([0.05, -0.02, 1.5], scale)
    rgb, alpha, depth, _ = brute_force(*scene, CAM.viewmat, CAM.K, CAM.width, CAM.height)
    assert alpha.max() > 0.1
    for r in run_all(scene, CAM):
        assert_close(r, {"rgb": rgb, "alpha": alpha, "depth": depth})


def test_near_plane_is_exclusive():
    """Camera z <= 0.2 is culled (float64 compare), just beyond it is drawn; identity view."""
    viewmat = np.eye(4)
    base = _one([0.0, 0.0, 0.2], [0.05, 0.05, 0.05], cam=spherical_camera(1, 0, 90, 55))
    W, H = CAM.width, CAM.height
    for z, visible in ((0.2, False), (0.2 + 1e-9, True)):
        sc = [np.array([[0.0, 0.0, z]])] + [a.astype(np.float64) for a in base[1:]]
        img = splat(*sc, viewmat, CAM.K, W, H)
        ref = splat_reference(*sc, viewmat, CAM.K, W, H)
        out = rasterize(*[torch.tensor(a) for a in sc], viewmat, CAM.K, W, H)
        np.testing.assert_allclose(img, ref, atol=1e-6)
        np.testing.assert_allclose(out["rgb"].numpy(), ref[..., :3], atol=1e-6)
        assert (img[..., 3].max() > 0.5) == visible
        assert (out["radii"][0].item() > 0) == visible


@pytest.mark.parametrize("field", ["means", "quats", "scales", "opacities", "colors", "viewmat", "K"])
def test_nan_is_rejected_with_the_argument_named(field):
    scene = random_scene(5, CAM, seed=0)
    args = dict(zip(["means", "quats", "scales", "opacities", "colors"], scene))
    args["viewmat"], args["K"] = CAM.viewmat.copy(), CAM.K.copy()
    args[field] = args[field].astype(np.float64).copy()
    args[field].flat[1] = np.nan if field != "K" else np.inf
    for fn in (splat, splat_reference):
        with pytest.raises(SplatInputError, match=field):
            fn(width=CAM.width, height=CAM.height, **args)
    targs = {k: (torch.tensor(v) if k not in ("viewmat", "K") else v) for k, v in args.items()}
    with pytest.raises(RasterizeError, match=field):
        rasterize(width=CAM.width, height=CAM.height, **targs)
    assert issubclass(RasterizeError, ValueError)


def test_gsplat_backend_requested_without_it_is_a_clear_error():
    scene = [torch.from_numpy(a) for a in random_scene(5, CAM, seed=0)]
    try:
        import gsplat  # noqa: F401
    except ImportError:
        match = "gsplat package is not installed"
    else:
        match = "needs CUDA tensors"
    with pytest.raises(RasterizeError, match=match):
        rasterize(*scene, CAM.viewmat, CAM.K, CAM.width, CAM.height, backend="gsplat")
    # auto on CPU tensors is the torch path
    a = rasterize(*scene, CAM.viewmat, CAM.K, CAM.width, CAM.height, backend="auto")["rgb"]
    b = rasterize(*scene, CAM.viewmat, CAM.K, CAM.width, CAM.height, backend="torch")["rgb"]
    assert torch.equal(a, b)


def test_reused_buffers_carry_nothing_from_frame_to_frame():
    """splat() draws a frame's arrays from its thread's reused buffers: a small scene after a large
    one, and the large one again, are the images of fresh buffers bit for bit, at other sizes too;
    and the stage functions given no buffers return arrays of their own."""
    from dwg.runtime.splat import bin_splats, composite_splats, prepare_splats

    big, small = random_scene(400, CAM, seed=21), random_scene(60, CAM, seed=22)
    small_cam = spherical_camera(2.4, 10.0, 80.0, 55.0, width=20, height=35)

    def fresh(scene, cam):
        prep = prepare_splats(*scene, cam.viewmat, cam.K, cam.width, cam.height)
        return composite_splats(prep, bin_splats(prep))[0]

    want = [fresh(big, CAM), fresh(small, small_cam), fresh(big, CAM)]
    got = [splat(*big, CAM.viewmat, CAM.K, CAM.width, CAM.height),
           splat(*small, small_cam.viewmat, small_cam.K, small_cam.width, small_cam.height),
           splat(*big, CAM.viewmat, CAM.K, CAM.width, CAM.height)]
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert want[0][..., 3].max() > 0.5 and want[1][..., 3].max() > 0.5  # real images
    a = prepare_splats(*big, CAM.viewmat, CAM.K, CAM.width, CAM.height)
    b = prepare_splats(*small, CAM.viewmat, CAM.K, CAM.width, CAM.height)
    assert not np.shares_memory(a.params, b.params) and a.params.shape[0] == 400


def test_opacity_aware_binning_drops_pairs_not_pixels():
    """The fast path bins a splat only into getRect tiles its alpha >= 1/255 box reaches: fewer
    (tile, splat) pairs than Inria's getRect binning, and bit for bit the same image."""
    from dwg.runtime.splat import bin_splats, check_inputs, composite_splats, prepare_splats
    from dwg.runtime.splat._reference import project_gaussians, tile_rects

    cam = spherical_camera(2.4, 20.0, 85.0, 55.0, width=160, height=160)
    scene = bench.avatar_scene(20_000, seed=4)
    scene[3][::3] = np.float32(0.02)  # faint splats: their 1/255 ellipse is much smaller than 3 sigma
    prep = prepare_splats(*scene, cam.viewmat, cam.K, 160, 160)
    bins = bin_splats(prep)
    args = check_inputs(*scene, cam.viewmat, cam.K, 160, 160)
    proj = project_gaussians(*args[:9], sh_degree=args[10])
    np.testing.assert_array_equal(prep.radii, proj.radii)
    inria = copy.copy(prep)
    inria.rects = np.stack(tile_rects(proj.means2d, proj.radii, 160, 160), axis=1)
    bins_i = bin_splats(inria)
    assert bins.ids.size < 0.85 * bins_i.ids.size, (bins.ids.size, bins_i.ids.size)
    img, dep = composite_splats(prep, bins)
    img_i, dep_i = composite_splats(inria, bins_i)
    assert (img[..., 3] > 0.5).mean() > 0.1  # a real image
    np.testing.assert_array_equal(img, img_i)
    np.testing.assert_array_equal(dep, dep_i)


@pytest.mark.parametrize("field", ["means", "quats", "scales", "opacities", "colors", "sh"])
def test_fast_path_finds_inf_in_float32_and_sh_inputs(field):
    """The fast path checks the per-Gaussian values inside its projection kernel (float32 kept as
    it is): an inf anywhere, even on a Gaussian behind the camera, is still named."""
    scene = [np.asarray(a, np.float32).copy() for a in random_scene(6, CAM, seed=1)]
    args = dict(zip(["means", "quats", "scales", "opacities", "colors"], scene))
    args["means"][4] = (0.0, 0.0, -5.0)  # behind the camera: culled, but its values are checked
    if field == "sh":
        args["colors"] = np.zeros((6, 4, 3), np.float32)
        args["colors"][4, 2, 1] = np.nan
        field = "colors"
    else:
        args[field].reshape(6, -1)[4, -1] = -np.inf
    with pytest.raises(SplatInputError, match=field):
        splat(viewmat=CAM.viewmat, K=CAM.K, width=CAM.width, height=CAM.height, **args)


def test_span_tables_are_the_pixel_sets_of_their_spans():
    """The compositor's lookup tables for a span of tile rows (or columns) lo..hi hold, block by
    block, exactly the block pixels in the span, and the blocks of the 4x4 grid it meets: checked
    against masks cut from a 16x16 boolean tile for every span."""
    from dwg.runtime.splat import _kernels as k

    spans = k._SPANS.view(np.uint64)
    for lo in range(16):
        for hi in range(lo, 16):
            for axis in (0, 1):  # rows, columns
                tile = np.zeros((16, 16), bool)
                if axis == 0:
                    tile[lo:hi + 1] = True
                else:
                    tile[:, lo:hi + 1] = True
                blocks = tile.reshape(4, 4, 4, 4).transpose(0, 2, 1, 3).reshape(16, 16)  # block, pixel in block
                pixels = [int(sum(1 << i for i in np.flatnonzero(blocks[b]))) for b in range(16)]
                grid = int(sum(1 << b for b in range(16) if blocks[b].any()))
                packed = int(spans[axis, lo * 16 + hi])
                for b in range(16):
                    g = b // 4 if axis == 0 else b % 4  # the block row or column holding block b
                    assert (packed >> (16 * g)) & 0xFFFF == pixels[b], (axis, lo, hi, b)
                assert int(spans[2 + axis, lo * 16 + hi]) == grid, (axis, lo, hi)


def test_tiles_are_taken_in_side_by_side_pairs_heaviest_first():
    """Every tile is composited once, in pairs of horizontal neighbours (an odd grid's last column
    alone), the pairs' list lengths non-increasing."""
    from dwg.runtime.splat import _kernels as k

    rng = np.random.default_rng(3)
    for gx, gy in ((4, 3), (5, 2), (1, 1), (21, 21)):
        costs = rng.integers(0, 50, gx * gy)
        pairs = k._tile_pairs(costs, gx)
        tiles = pairs[pairs >= 0]
        np.testing.assert_array_equal(np.sort(tiles), np.arange(gx * gy))
        for a, b in pairs:
            assert a % gx % 2 == 0 and (b == a + 1 and b // gx == a // gx or b == -1 and a % gx == gx - 1)
        weight = [costs[a] + (costs[b] if b >= 0 else 0) for a, b in pairs]
        assert all(x >= y for x, y in zip(weight, weight[1:]))


def test_fast_depth_order_is_the_stable_argsort():
    """The packed-key sort (depth bits with the index in the low bits, written by the projection
    kernel, then a fix-up of runs whose truncated depths tie) gives the stable float64 order:
    exact ties, ties in the low mantissa bits only, and hidden splats."""
    from dwg.runtime.splat import prepare_splats
    from dwg.runtime.splat._reference import depth_order

    rng = np.random.default_rng(7)
    K = np.array([[50.0, 0, 16], [0, 50, 16], [0, 0, 1]])
    for n in (0, 1, 2, 777, 5000):
        for depths in (rng.uniform(0.3, 5.0, n), np.round(rng.uniform(0.3, 5.0, n), 1),
                       2.0 + rng.integers(0, 6, n) * 4.440892098500626e-16):
            drawn = rng.random(n) < 0.8
            # On the optical axis with the identity view, a splat's camera depth is its z exactly.
            means = np.zeros((n, 3))
            means[:, 2] = depths
            opacities = np.where(drawn, 0.5, 1e-3)  # under 1/255: not drawn
            prep = prepare_splats(means, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), 0.01), opacities,
                                  np.full((n, 3), 0.5), np.eye(4), K, 32, 32)
            expect = depth_order(depths, drawn.astype(np.int32))
            np.testing.assert_array_equal(prep.order, expect)


def _loaded_after(code: str) -> dict:
    """Which of numba / onnxruntime a fresh interpreter holds after running ``code``."""
    probe = code + "\nimport sys\nprint(*('numba' in sys.modules, 'onnxruntime' in sys.modules))"
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    numba_in, ort_in = res.stdout.split()
    return {"numba": numba_in == "True", "onnxruntime": ort_in == "True"}


def test_trainer_and_conventions_do_not_load_numba():
    # The torch rasteriser reads only the conventions; numba comes with the CPU fast path alone.
    assert _loaded_after("import dwg.train.render") == {"numba": False, "onnxruntime": False}
    assert _loaded_after("import dwg.runtime.splat")["numba"] is False
    assert _loaded_after("import dwg.runtime.cameras") == {"numba": False, "onnxruntime": False}
    # The probe sees numba when it is there: the kernels module and a fast render load it.
    assert _loaded_after("import dwg.runtime.splat._kernels")["numba"] is True
    assert _loaded_after("from dwg.runtime.splat import bin_splats")["numba"] is True


def test_splat_package_is_not_shadowed_by_a_function():
    import dwg.runtime
    import dwg.runtime.splat as package
    from dwg.runtime import splat as same

    assert same is package and callable(package.splat) and package.splat is splat
    assert dwg.runtime.splat_reference is splat_reference and dwg.runtime.SplatInputError is SplatInputError



_FRESH_INSTALL = """
import json, sys
import numpy as np
from dwg.runtime.splat import _kernels as k, splat, start_compiling
kernels = (k._project_slice, k._bin_count, k._bin_fill, k._composite_worker)
start_compiling()
child = k._helper
rng = np.random.default_rng(0)
n, f32 = 300, np.float32
scene = dict(means=(rng.normal(size=(n, 3)) * 0.3 + [0, 0, 3]).astype(f32), quats=rng.normal(size=(n, 4)).astype(f32),
             scales=np.full((n, 3), 0.05, f32), opacities=np.full(n, 0.7, f32), colors=rng.random((n, 3)),
             viewmat=np.eye(4), K=np.array([[60.0, 0, 24], [0, 60, 20], [0, 0, 1]]), width=48, height=40)
image = splat(**scene)
start_compiling()  # cached now: no second child
np.savez(sys.argv[1], image=image, **{key: v for key, v in scene.items() if key not in ("width", "height")})
print(json.dumps({"child": None if child is None else child.returncode, "again": k._helper is None,
                  "signatures": [len(d.signatures) for d in kernels],
                  "hits": [sum(d.stats.cache_hits.values()) for d in kernels]}))
"""


def test_fresh_install_compiles_the_kernels_in_two_processes_once(tmp_path):
    # dwg-play's first frame on a fresh install: a child caches the projection kernel while this
    # process compiles binning and compositing; then each kernel holds one signature, the one the
    # child compiled comes from numba's cache, and the image is the one an in-process compile gives.
    import json
    import os

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba"))
    out = tmp_path / "frame.npz"
    res = subprocess.run([sys.executable, "-c", _FRESH_INSTALL, str(out)], env=env, capture_output=True, text=True,
                         check=True)
    got = json.loads(res.stdout.strip().splitlines()[-1])
    assert got["child"] == 0 and got["again"] is True
    assert got["signatures"] == [1, 1, 1, 1]
    assert got["hits"] == [1, 0, 0, 0]  # the projection from the child's cache; the rest compiled here
    saved = dict(np.load(out))
    image = saved.pop("image")
    want = splat(**saved, width=48, height=40)
    assert np.array_equal(image, want) and want[..., 3].max() > 0.5


def test_to_rgb8_rounds_like_numpy_in_one_pass():
    """The uint8 conversion of a rendered frame equals numpy's clip * 255 + 0.5 in float32, also at
    the rounding boundaries and outside [0, 1], and over a background image."""
    from dwg.runtime.splat import to_rgb8

    rng = np.random.default_rng(0)
    rgba = rng.uniform(-0.2, 1.2, (37, 53, 4)).astype(np.float32)
    edges = np.float32([(k + 0.5) / 255 for k in range(255)])
    rgba[:5, :51, 0] = edges[:255].reshape(5, 51)  # x * 255 lands on (or next to) a half
    rgba[5, :3, :3] = [[-0.0, 0.0, 1.0], [np.nextafter(np.float32(1), np.float32(2)), 2.0, -1.0], [0.5, 0.25, 1e-9]]
    want = (np.clip(rgba[..., :3], 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    got = to_rgb8(rgba)
    assert got.dtype == np.uint8 and got.shape == (37, 53, 3)
    np.testing.assert_array_equal(got, want)
    image = rng.random((37, 53, 3))
    want = (np.clip(rgba[..., :3] + (1.0 - rgba[..., 3:4]) * image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    np.testing.assert_array_equal(to_rgb8(rgba, image), want)
