"""Stage I NeRF pieces: the hash grid against its formula, trunc_exp, slab transmittance, ONNX export."""
import math

import numpy as np
import pytest
import torch

from dwg.train.nerf.encoding import HashGridEncoding, level_resolutions
from dwg.train.nerf.field import NGPField, trunc_exp
from dwg.train.nerf.renderer import OccupancyGrid, render_rays


def _reference_encoding(enc: HashGridEncoding, x: np.ndarray) -> np.ndarray:
    """Direct per-point, per-level evaluation of the Instant-NGP formula with Python integers."""
    table = enc.embeddings.detach().double().numpy()
    L, F, T = enc.num_levels, enc.features_per_level, 2**enc.log2_table_size
    s = 2.0 ** (math.log2(enc.finest_resolution / enc.base_resolution) / (L - 1))
    out = np.zeros((len(x), L * F))
    offset = 0
    for level in range(L):
        res = math.ceil(enc.base_resolution * s**level - 1e-9)
        size = min(T, (res + 1) ** 3)
        for n, p in enumerate(x):
            u = np.clip((p + enc.bound) / (2 * enc.bound), 0.0, 1.0) * res
            lo = [min(int(math.floor(c)), res - 1) for c in u]
            acc = np.zeros(F)
            for dx in (0, 1):
                for dy in (0, 1):
                    for dz in (0, 1):
                        i, j, k = lo[0] + dx, lo[1] + dy, lo[2] + dz
                        if (res + 1) ** 3 <= T:
                            idx = i + j * (res + 1) + k * (res + 1) ** 2
                        else:
                            idx = ((i * 1) ^ (j * 2654435761) ^ (k * 805459861)) % T
                        wx = u[0] - lo[0] if dx else 1 - (u[0] - lo[0])
                        wy = u[1] - lo[1] if dy else 1 - (u[1] - lo[1])
                        wz = u[2] - lo[2] if dz else 1 - (u[2] - lo[2])
                        acc += wx * wy * wz * table[offset + idx]
            out[n, level * F:(level + 1) * F] = acc
        offset += size
    return out


def test_hash_grid_matches_direct_formula():
    torch.manual_seed(0)
    enc = HashGridEncoding(num_levels=6, features_per_level=2, log2_table_size=10, base_resolution=4,
                           finest_resolution=96, bound=1.5, init_scale=1.0)
    # Both kinds of level are exercised: dense while (R+1)^3 <= 1024, hashed above.
    assert not bool(enc.hashed[0]) and bool(enc.hashed[-1])
    rng = np.random.default_rng(1)
    x = rng.uniform(-1.6, 1.6, size=(40, 3))  # some points outside the cube (clamped)
    x = np.concatenate([x, [[1.5, 1.5, 1.5], [-1.5, -1.5, -1.5], [0.0, 0.0, 0.0]]])
    got = enc(torch.tensor(x, dtype=torch.float32)).detach().double().numpy()
    # Reference in float64 from float32-rounded inputs.
    want = _reference_encoding(enc, x.astype(np.float32).astype(np.float64))
    np.testing.assert_allclose(got, want, atol=2e-5, rtol=1e-4)


def test_hash_grid_int32_indices_match_the_formula_at_paper_resolutions(tmp_path):
    """Up to a finest resolution of 4096 the hash products j * 2654435761 exceed int32; the torch formulation,
    its ONNX export and the numba kernels (int64) must still read the same rows: with unit-scale tables a
    wrong row moves a feature by O(1); float32 positions at 4096 cells move one by ~1e-4 against the float64
    reference and the kernels (which interpolate in float64), and by < 1e-6 between torch and onnxruntime."""
    import onnxruntime as ort

    torch.manual_seed(0)
    enc = HashGridEncoding(num_levels=16, features_per_level=2, log2_table_size=14, base_resolution=16,
                           finest_resolution=4096, bound=2.0, init_scale=1.0).eval()
    assert enc.index_dtype == torch.int32 and enc.runs == [(0, 2, False), (2, 16, True)]
    rng = np.random.default_rng(3)
    edge = np.float32(np.nextafter(np.float32(2.0), np.float32(0.0)))
    corners = np.array([[a, b, c] for a in (-2, 0, 2) for b in (-2, edge, 2) for c in (-2, 2, 2.5)], np.float32)
    x = np.concatenate([rng.uniform(-2, 2, (60, 3)).astype(np.float32), corners])  # u = 0, u = 1, just below 1
    want = _reference_encoding(enc, x.astype(np.float64))
    with torch.no_grad():
        got = enc.forward_torch(torch.from_numpy(x)).numpy()
        kernel = enc(torch.from_numpy(x)).numpy()
    np.testing.assert_allclose(got, want, atol=2e-3)
    np.testing.assert_allclose(got, kernel, atol=2e-3)
    path = tmp_path / "enc.onnx"
    torch.onnx.export(enc, (torch.from_numpy(x[:8]),), str(path), dynamo=True, opset_version=18,
                      external_data=False, input_names=["points"], dynamic_shapes={"x": {0: torch.export.Dim("n")}})
    onnx_out = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(None, {"points": x})[0]
    np.testing.assert_allclose(onnx_out, got, atol=1e-6, rtol=0)


def test_level_resolutions_follow_reference_numbers():
    res = level_resolutions(16, 16, 2048 * 2.0)
    assert res[0] == 16 and res[-1] == 4096
    s = 2 ** (math.log2(4096 / 16) / 15)
    assert res == [math.ceil(16 * s**l - 1e-9) for l in range(16)]


def test_hash_grid_gradient_is_the_interpolation_weights():
    torch.manual_seed(0)
    enc = HashGridEncoding(num_levels=3, features_per_level=2, log2_table_size=8, base_resolution=4,
                           finest_resolution=32, bound=1.0)
    x = torch.tensor([[0.1, -0.3, 0.7]])
    out = enc(x)
    out[0, 2].backward()  # level 1, feature 0: the gradient rows sum to one (partition of unity)
    g = enc.embeddings.grad
    assert torch.allclose(g[:, 0].sum(), torch.tensor(1.0), atol=1e-6)
    assert torch.count_nonzero(g[:, 0]) <= 8 and torch.count_nonzero(g[:, 1]) == 0


def test_trunc_exp_forward_and_clamped_gradient():
    x = torch.tensor([-20.0, 0.0, 3.0, 20.0], requires_grad=True)
    y = trunc_exp(x)
    assert torch.allclose(y, torch.exp(x.detach()))
    y.sum().backward()
    want = torch.exp(torch.tensor([-15.0, 0.0, 3.0, 15.0]))
    assert torch.allclose(x.grad, want)


def _slab_field(sigma, half, colour):
    def fn(p):
        inside = (p[:, 2].abs() < half).float()
        return sigma * inside, torch.tensor(colour).expand(p.shape[0], 3) * 1.0
    return fn


@pytest.mark.parametrize("use_grid", [False, True])
def test_constant_density_slab_matches_analytic_transmittance(use_grid):
    sigma, half, z0 = 2.0, 0.5, -1.8
    colour, bg = (0.2, 0.6, 0.9), torch.tensor([1.0, 0.5, 0.0])
    fn = _slab_field(sigma, half, colour)
    occ = None
    if use_grid:
        occ = OccupancyGrid(resolution=16, bound=2.0)  # cells of 0.25: slab faces on cell faces
        occ.update(lambda p: fn(p)[0], decay=0.95, threshold=10.0)
        assert 0.2 < occ.occupancy_fraction() < 0.3
    xy = torch.tensor([[0.0, 0.0], [0.3, -0.2], [-0.7, 0.9]])
    o = torch.cat([xy, torch.full((3, 1), z0)], dim=1)
    d = torch.tensor([[0.0, 0.0, 1.0]]).expand(3, 3)
    out = render_rays(fn, o, d, bound=2.0, near=0.1, max_steps=4096, occupancy=occ, background=bg)
    L = 2 * half
    op = 1 - math.exp(-sigma * L)
    ta = -half - z0
    depth = ta * op + (1 / sigma - math.exp(-sigma * L) * (L + 1 / sigma))
    assert torch.allclose(out["opacity"], torch.full((3,), op), atol=3e-3)
    assert torch.allclose(out["depth"], torch.full((3,), depth), atol=3e-3)
    rgb = torch.tensor(colour) * op + (1 - op) * bg
    assert torch.allclose(out["rgb"], rgb.expand(3, 3), atol=3e-3)


def test_rays_missing_the_cube_render_background():
    fn = _slab_field(5.0, 0.5, (1.0, 1.0, 1.0))
    o = torch.tensor([[3.0, 3.0, -3.0]])
    d = torch.tensor([[0.0, 0.0, 1.0]])
    out = render_rays(fn, o, d, max_steps=64, background=torch.tensor([0.0, 1.0, 0.0]))
    assert out["samples"] == 0 and float(out["opacity"]) == 0.0
    assert torch.equal(out["rgb"][0], torch.tensor([0.0, 1.0, 0.0]))


def test_field_exports_to_onnx_and_matches(tmp_path):
    import onnx  # noqa: F401 (export extra; a missing one must fail here, not skip)
    import onnxruntime as ort

    torch.manual_seed(0)
    field = NGPField(num_levels=4, log2_table_size=10, base_resolution=4, finest_resolution=64,
                     bound=2.0, init_scale=0.5, hidden_dim=16).eval()
    x = torch.rand(256, 3) * 4 - 2
    path = tmp_path / "field.onnx"
    torch.onnx.export(field, (x,), str(path), dynamo=True, opset_version=18, external_data=False,
                      input_names=["points"], output_names=["raw_density", "raw_colour"],
                      dynamic_shapes={"x": {0: torch.export.Dim("n")}})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    x2 = torch.rand(100, 3) * 4 - 2
    dens, col = sess.run(None, {sess.get_inputs()[0].name: x2.numpy()})
    with torch.no_grad():
        rd, rc = field(x2)
    np.testing.assert_allclose(dens, rd.numpy(), atol=1e-5)
    np.testing.assert_allclose(col, rc.numpy(), atol=1e-5)


def test_cpu_kernels_match_the_torch_formulation():
    """The numba encoding (forward and table gradient) and marcher against the torch/dense formulations."""
    torch.manual_seed(0)
    enc = HashGridEncoding(num_levels=6, features_per_level=2, log2_table_size=10, base_resolution=4,
                           finest_resolution=96, bound=1.5, init_scale=1.0)
    x = torch.rand(3000, 3) * 3.4 - 1.7
    g = torch.randn(3000, enc.output_dim)
    grads = []
    for fast in (False, True):
        enc.cpu_kernel = fast
        enc.embeddings.grad = None
        out = enc(x)
        (out * g).sum().backward()
        grads.append((out.detach(), enc.embeddings.grad.clone()))
    torch.testing.assert_close(grads[1][0], grads[0][0], atol=2e-5, rtol=1e-5)
    torch.testing.assert_close(grads[1][1], grads[0][1], atol=1e-4, rtol=1e-5)

    from dwg.runtime.cameras import spherical_camera
    from dwg.train.nerf.renderer import camera_rays, march_rays

    occ = OccupancyGrid(resolution=16, bound=2.0)
    occ.occupied.copy_(torch.rand(16**3, generator=torch.Generator().manual_seed(1)) > 0.5)
    o, d = camera_rays(spherical_camera(2.0, 30.0, 80.0, 50.0, (0.0, -0.2, 0.0), 24, 24))
    a, b = (march_rays(o, d, 2.0, 0.1, 96, occ, True, torch.Generator().manual_seed(0), dense=dn)
            for dn in (False, True))
    assert a["ray"].numel() > 1000 and a["num_steps"] == b["num_steps"]
    for key in ("ray", "step", "t", "points"):
        assert torch.equal(a[key], b[key]), key


def test_fused_composite_matches_autograd_of_the_torch_formulation():
    """Outputs and analytic backward of the numba compositor against autograd through the torch one."""
    from dwg.train.nerf.renderer import composite

    gen = torch.Generator().manual_seed(0)
    n = 40
    counts = torch.randint(0, 30, (n,), generator=gen)
    ray = torch.repeat_interleave(torch.arange(n), counts)
    step = torch.cat([torch.sort(torch.randperm(40, generator=gen)[:c])[0] for c in counts.tolist()])
    smp = {"ray": ray, "step": step, "t": step.float() * 0.05 + 0.3, "dt": 0.05, "num_steps": 40}
    sigma0, colour0 = torch.rand(len(ray), generator=gen) * 20, torch.rand(len(ray), 3, generator=gen)
    probe = [torch.rand(n, 3, generator=gen), torch.rand(n, generator=gen), torch.rand(n, generator=gen)]
    res = []
    for fused in (False, True):
        sigma, colour = sigma0.clone().requires_grad_(), colour0.clone().requires_grad_()
        out = composite(sigma, colour, smp, n, torch.tensor([0.2, 0.3, 0.4]), fused=fused)
        loss = (out["rgb"] * probe[0]).sum() + (out["opacity"] * probe[1]).sum() + (out["depth"] * probe[2]).sum()
        loss.backward()
        res.append([out["rgb"].detach(), out["opacity"].detach(), out["depth"].detach(), sigma.grad, colour.grad])
    assert float(res[0][1].max()) > 0.99 and float(res[0][3].abs().max()) > 1e-3  # opaque rays and live gradients
    for a, b in zip(*res):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-5)


def test_partial_occupancy_update_visits_a_fraction_and_keeps_the_rest():
    occ = OccupancyGrid(resolution=16, bound=2.0)
    occ.density.fill_(5.0)
    occ.density[:2048] = 0.0  # half the cells start empty, so the occupied half is 2048 cells
    occ.occupied.copy_(occ.density > 1.0)
    occ.update(lambda p: torch.zeros(p.shape[0]), decay=0.5, threshold=10.0,
               generator=torch.Generator().manual_seed(0), fraction=0.1)
    visited = occ.density[2048:] == 2.5  # occupied cells that were refreshed decayed to 5 * 0.5
    kept = occ.density[2048:] == 5.0
    assert bool((visited | kept).all())
    # ~410 uniform draws (half land in the occupied half) + ~410 draws among the occupied, minus repeats.
    assert 350 < int(visited.sum()) < 650, int(visited.sum())
    # Threshold = mean cache (~2.2) < 2.5: refreshed and kept cells stay occupied, the empty half stays empty.
    assert bool(occ.occupied[2048:].all()) and not bool(occ.occupied[:2048].any())
