"""View synthesis by forward splatting (pipeline/splat.py): the paper's algorithm and the z-buffer."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from splat_reference import splat_reference

from exaug.pipeline.splat import fill_holes, splat


def grid_uv(h, w, B=1):
    vv, uu = torch.meshgrid(torch.arange(h, dtype=torch.float32), torch.arange(w, dtype=torch.float32),
                            indexing="ij")
    return torch.stack([uu, vv], -1).reshape(1, h * w, 2).expand(B, -1, -1).contiguous()


def random_case(seed=1, B=2, N=300, H=12, W=15):
    g = torch.Generator().manual_seed(seed)
    uv = torch.rand(B, N, 2, generator=g) * torch.tensor([W + 2.0, H + 2.0]) - 1
    uv[:, :20] = uv[:, :20].round()  # some exactly on pixel centres / grid lines
    uv[:, 20:30, 0] = uv[:, 20:30, 0].round()
    d = torch.rand(B, N, generator=g) * 5 + 0.1
    d[:, 5], d[:, 6], d[:, 7], d[:, 8] = float("nan"), float("inf"), -1.0, 0.0
    d[:, 30:40] = d[:, 40:50]  # exact depth ties
    c = torch.rand(B, N, 3, generator=g)
    return uv, d, c, H, W


@pytest.mark.parametrize("method", ["paper", "nearest"])
def test_identity_grid_is_reproduced_exactly(method):
    h, w = 7, 9
    colors = torch.rand(2, h * w, 3)
    uv = grid_uv(h, w, 2)
    # projection round-off (well under 1/512 px) must not matter
    uv = uv + (torch.rand_like(uv) - 0.5) * 1e-4
    # a surface (tilted plane, 5 % depth noise): the see-through test of the paper variant
    # only blanks a pixel enclosed by a surface > 20 % nearer on both sides
    depth = 2.0 + 0.05 * uv[..., 0] + 0.1 * torch.rand(2, h * w)
    img, valid = splat(uv, depth, colors, h, w, method=method)
    assert valid.all()
    assert torch.equal(img, colors.view(2, h, w, 3).permute(0, 3, 1, 2))


@pytest.mark.parametrize("backend", ["torch", "kernel"])
def test_background_showing_through_a_sparse_surface_is_replaced(backend, request):
    if backend == "kernel":
        request.getfixturevalue("render_kernel")
    # A near wall (depth 1, colour 1) magnified: its points 3 px apart along rows, so the
    # four corner images leave column gaps.  A far wall (depth 5, colour 0) behind it, dense,
    # fills those gaps in the merge ("bleeding").  Right of u = 12 only the far wall.
    H, W = 8, 20
    near = [(float(u), float(v)) for v in range(H) for u in range(0, 13, 3)]
    far = [(float(u), float(v)) for v in range(H) for u in range(W)]
    uv = torch.tensor([near + far])
    depth = torch.tensor([[1.0] * len(near) + [5.0] * len(far)])
    col = torch.tensor([[[1.0]] * len(near) + [[0.0]] * len(far)])
    plain, _ = splat(uv, depth, col, H, W, visibility_radius=0, backend=backend)
    img, valid = splat(uv, depth, col, H, W, backend=backend)
    assert plain[0, 0, :, 1].max() == 0.0  # the far wall shows through without the test
    assert valid.all()
    assert torch.all(img[0, 0, :, :13] == 1.0)  # gaps filled from the near wall
    assert torch.all(img[0, 0, :, 13:] == 0.0)  # the far wall beside the silhouette stays
    ref, rvalid = splat_reference(uv, depth, col, H, W)
    assert np.array_equal(rvalid, valid.numpy()) and np.abs(ref - img.numpy()).max() < 1e-6
    nearest, _ = splat(uv, depth, col, H, W, method="nearest", fill_holes=False, backend=backend)
    assert nearest[0, 0, :, 1].max() == 0.0  # the nearest z-buffer stays plain


def test_paper_blends_neighbours_within_tolerance_of_nearest():
    # Off-grid by 0.25 px: the paper variant blends up to four points per pixel by design.
    h, w = 16, 16
    yy, xx = torch.meshgrid(torch.arange(h).float(), torch.arange(w).float(), indexing="ij")
    smooth = torch.stack([xx / w, yy / h, (xx + yy) / (w + h)], -1).reshape(1, -1, 3)
    uv = grid_uv(h, w) + 0.25
    img, valid = splat(uv, torch.ones(1, h * w), smooth, h, w, method="paper")
    ref = smooth.view(1, h, w, 3).permute(0, 3, 1, 2)
    inner = valid.clone()
    inner[:, :2] = inner[:, :, :2] = False
    # documented tolerance: a smooth image moves by less than its local gradient x 1 px
    assert (img - ref).abs()[:, :, inner[0]].max() < 1.5 / w


@pytest.mark.parametrize("method", ["paper", "nearest"])
def test_nearer_point_wins_regardless_of_order(method):
    uv = torch.tensor([[[2.0, 1.0], [2.0, 1.0], [2.0, 1.0]]])
    d = torch.tensor([[5.0, 1.0, 3.0]])
    c = torch.tensor([[[1.0], [2.0], [3.0]]])
    for perm in ([0, 1, 2], [2, 1, 0], [1, 0, 2], [2, 0, 1]):
        img, valid = splat(uv[:, perm], d[:, perm], c[:, perm], 3, 4, method=method, fill_holes=False)
        assert valid.sum() == 1 and img[0, 0, 1, 2].item() == 2.0


def test_depth_ties_go_to_the_lower_point_index():
    uv = torch.tensor([[[1.0, 1.0], [1.0, 1.0]]])
    c = torch.tensor([[[7.0], [9.0]]])
    img, _ = splat(uv, torch.tensor([[2.0, 2.0]]), c, 3, 3, fill_holes=False)
    assert img[0, 0, 1, 1].item() == 7.0


def test_invalid_points_never_land():
    uv = torch.tensor([[[1.0, 1.0]] * 5 + [[float("nan"), 1.0], [1e30, -1e30]]])
    d = torch.tensor([[float("nan"), float("inf"), -1.0, 0.0, -0.0, 1.0, 1.0]])
    c = torch.ones(1, 7, 3)
    for m in ("paper", "nearest"):
        img, valid = splat(uv, d, c, 3, 3, method=m)
        assert not valid.any() and img.abs().sum() == 0


@pytest.mark.parametrize("method", ["paper", "nearest"])
@pytest.mark.parametrize("fill", [False, True])
def test_fast_and_reference_agree(method, fill):
    uv, d, c, H, W = random_case()
    img, valid = splat(uv, d, c, H, W, method=method, fill_holes=fill, fill_min_neighbours=1)
    ref, rvalid = splat_reference(uv, d, c, H, W, method=method, fill_holes=fill, fill_min_neighbours=1)
    assert np.array_equal(valid.numpy(), rvalid)
    assert np.abs(img.numpy() - ref).max() < 1e-5


def test_paper_merge_weights_by_corner_distance():
    # Point A at (u, v) = (0.25, 0): corners (0,0) and (1,0), each twice (ceil v = floor v);
    # l = 0.25, 0.75, 0.25, 0.75, sum 2: w = 0.875 at (0,0), 0.625 at (1,0).
    # Point B exactly on (1, 0), farther: all four of its corners are (1, 0), w = 1.
    uv = torch.tensor([[[0.25, 0.0], [1.0, 0.0]]])
    col = torch.tensor([[[4.0], [8.0]]])
    img, valid = splat(uv, torch.tensor([[1.0, 2.0]]), col, 1, 2, fill_holes=False)
    assert valid.all() and img[0, 0, 0, 0].item() == 4.0
    # At (1, 0) the two ceil-u images are won by A (nearer), the two floor-u images
    # only ever see B: (2 * 0.625 * 4 + 2 * 1 * 8) / (2 * 0.625 + 2).
    assert img[0, 0, 0, 1].item() == pytest.approx((2 * 0.625 * 4 + 2 * 8) / (2 * 0.625 + 2))
    # B nearer: it wins all four images at (1, 0).
    img, _ = splat(uv, torch.tensor([[1.0, 0.5]]), col, 1, 2, fill_holes=False)
    assert img[0, 0, 0, 1].item() == 8.0 and img[0, 0, 0, 0].item() == 4.0


def test_hole_fill_interpolates_and_respects_limits():
    h, w = 5, 9
    img = torch.arange(w, dtype=torch.float32).expand(1, 1, h, w).clone()
    valid = torch.ones(1, h, w, dtype=torch.bool)
    valid[0, 2, 4] = False  # a one-pixel hole in a linear ramp: closest four are 3, 5 (row), 4, 4 (column)
    img[0, 0, 2, 4] = 0
    out, v = fill_holes(img, valid, max_distance=3)
    assert v.all()
    # distances 1,1,1,1 -> equal weights: (3 + 5 + 4 + 4) / 4
    assert out[0, 0, 2, 4].item() == pytest.approx(4.0)
    # a wide gap (columns 1..7 blank) beyond max_distance stays blank in the middle
    valid2 = torch.zeros(1, h, w, dtype=torch.bool)
    valid2[0, :, 0] = valid2[0, :, 8] = True
    out2, v2 = fill_holes(img, valid2, max_distance=3, min_neighbours=2)
    assert not v2[0, :, 4].any()  # 4 px from both sides
    assert not v2[0, :, 1].any()  # only one side within reach: no extrapolation with min 2
    out3, v3 = fill_holes(img, valid2, max_distance=4, min_neighbours=2)
    assert v3[0, :, 4].all() and out3[0, 0, 2, 4].item() == pytest.approx(4.0)  # (0 + 8) / 2
    assert torch.equal(out3[0, 0, 2][valid2[0, 2]], img[0, 0, 2][valid2[0, 2]])  # filled pixels untouched


def test_mask_limits_valid_pixels():
    uv, d, c, H, W = random_case()
    mask = torch.zeros(H, W, dtype=torch.bool)
    mask[:, : W // 2] = True
    img, valid = splat(uv, d, c, H, W, mask=mask)
    assert not valid[:, :, W // 2:].any() and img[:, :, :, W // 2:].abs().sum() == 0


def test_results_are_identical_run_to_run_and_batched_vs_single():
    uv, d, c, H, W = random_case(seed=3, B=3, N=2000, H=20, W=24)
    a, av = splat(uv, d, c, H, W)
    b, bv = splat(uv, d, c, H, W)
    assert torch.equal(a, b) and torch.equal(av, bv)
    one, onev = splat(uv[1:2], d[1:2], c[1:2], H, W)
    assert torch.equal(one[0], a[1]) and torch.equal(onev[0], av[1])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_matches_cpu_exactly():
    uv, d, c, H, W = random_case(seed=4, B=3, N=5000, H=32, W=40)
    for m in ("paper", "nearest"):
        a, av = splat(uv, d, c, H, W, method=m)
        b, bv = splat(uv.cuda(), d.cuda(), c.cuda(), H, W, method=m)
        assert torch.equal(av, bv.cpu()) and torch.equal(a, b.cpu())


@pytest.mark.usefixtures("render_kernel")
@pytest.mark.parametrize("method", ["paper", "nearest"])
def test_the_torch_splat_gives_the_kernels_bits_from_the_same_pixel_coordinates(method):
    uv, d, c, H, W = random_case(seed=5, B=3, N=3000, H=20, W=31)
    uv[:, 50] = float("nan")
    uv[:, 51] = 1e30
    for fill in (False, True):
        for mn in (1, 2):
            a, av = splat(uv, d, c, H, W, method=method, fill_holes=fill, fill_min_neighbours=mn, backend="torch")
            b, bv = splat(uv, d, c, H, W, method=method, fill_holes=fill, fill_min_neighbours=mn, backend="kernel")
            assert torch.equal(av, bv) and torch.equal(a, b)
