"""Camera models: OpenCV agreement, round trips, image transforms, mounts, back-projection."""

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from exaug.pipeline import geometry as geo
from exaug.pipeline.cameras import Camera, backproject
from exaug.pipeline.manifests import ManifestError, load_camera

MANIFESTS = Path(__file__).resolve().parents[1] / "manifests" / "cameras"

PINHOLE = dict(model="pinhole", width=640, height=480, fx=500.0, fy=510.0, cx=321.0, cy=238.5,
               k1=-0.28, k2=0.07, p1=0.001, p2=-0.0005, k3=0.002)
KB = dict(model="kannala_brandt", width=640, height=480, fx=270.0, fy=268.0, cx=320.0, cy=240.0,
          k1=0.02, k2=-0.005, k3=0.001, k4=-0.0002)
CAMERAS = {
    "pinhole": PINHOLE,
    "kannala_brandt": KB,
    "ucm": dict(model="ucm", width=640, height=480, fx=268.0, fy=266.0, cx=320.0, cy=240.0, alpha=0.638),
    "ucm_low": dict(model="ucm", width=64, height=48, fx=40.0, fy=40.0, cx=32.0, cy=24.0, alpha=0.3),
    "eucm": dict(model="eucm", width=640, height=480, fx=260.0, fy=262.0, cx=320.0, cy=240.0, alpha=0.6, beta=1.1),
    "double_sphere": dict(model="double_sphere", width=640, height=480, fx=201.0, fy=200.0, cx=320.0, cy=240.0,
                          xi=-0.256, alpha=0.568),
    "equirectangular": dict(model="equirectangular", width=128, height=64),
    "dual_fisheye": dict(model="dual_fisheye", width=1280, height=720, fx=174.9, fy=174.9, cx=310.0, cy=321.0,
                         cx_rear=971.0, cy_rear=321.0, lens_roll=math.pi / 2, lens_radius=300.0, k1=0.01),
    "learned": dict(model="learned", width=416, height=128, slopes=[1.0, 0.5, 0.2, 0.1],
                    widths=[0.3, 0.3, 0.2, 0.2], sx=0.8, sy=0.5, ox=0.02, oy=-0.01),
}


def cam(name):
    return Camera.from_manifest(CAMERAS[name])


def random_points(n, seed=0, min_z=None):
    g = torch.Generator().manual_seed(seed)
    P = torch.randn(n, 3, generator=g, dtype=torch.float64) * 2.0
    if min_z is not None:
        P[:, 2] = P[:, 2].abs() + min_z
    return P


def random_pixels(c, n=4000, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor(
        [c.width - 1.0, c.height - 1.0]) + 0.0


# ---------------------------------------------------------------------------- OpenCV


def test_pinhole_projection_matches_opencv():
    c = cam("pinhole")
    P = random_points(3000, min_z=1.0).numpy()
    K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])
    D = np.array([PINHOLE[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), K, D)
    uv, valid = c.project(torch.from_numpy(P), in_image=False)
    assert valid.all()
    assert np.abs(uv.numpy() - ref[:, 0]).max() < 1e-3


def test_pinhole_unprojection_matches_opencv_undistort():
    c = cam("pinhole")
    uv = random_pixels(c, 2000)
    rays, valid = c.unproject(uv)
    K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])
    D = np.array([PINHOLE[k] for k in ("k1", "k2", "p1", "p2", "k3")])
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-12)
    ref = cv2.undistortPoints(uv.numpy()[:, None], K, D, criteria=crit)[:, 0]
    ours = (rays[:, :2] / rays[:, 2:]).numpy()
    assert valid.all()
    assert np.abs(ours - ref).max() * c.fx < 1e-3


def test_kannala_brandt_matches_opencv_fisheye_below_180():
    c = cam("kannala_brandt")
    P = random_points(3000, min_z=0.05).numpy()
    K = np.array([[c.fx, 0, c.cx], [0, c.fy, c.cy], [0, 0, 1.0]])
    D = np.array([KB[k] for k in ("k1", "k2", "k3", "k4")])
    ref, _ = cv2.fisheye.projectPoints(P[None], np.zeros(3), np.zeros(3), K, D)
    uv, valid = c.project(torch.from_numpy(P), in_image=False)
    assert valid.all()
    assert np.abs(uv.numpy() - ref[0]).max() < 1e-3
    # and OpenCV's undistortion agrees with our Newton solve inside the image
    uvp = random_pixels(c, 1000)
    rays, ok = c.unproject(uvp)
    und = cv2.fisheye.undistortPoints(uvp.numpy()[None], K, D)[0]
    assert ok.all()
    assert np.abs((rays[:, :2] / rays[:, 2:]).numpy() - und).max() * c.fx < 1e-3


def test_kitti_manifest_matches_opencv():
    c = Camera.from_manifest(load_camera(MANIFESTS / "kitti_00_cam2.yaml"))
    P = random_points(500, min_z=2.0).numpy()
    ref, _ = cv2.projectPoints(P, np.zeros(3), np.zeros(3), np.array(
        [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1.0]]), np.zeros(5))
    uv, _ = c.project(torch.from_numpy(P), in_image=False)
    assert np.abs(uv.numpy() - ref[:, 0]).max() < 1e-3


# ---------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_unproject_project_round_trip_every_model(name):
    c = cam(name)
    uv = random_pixels(c, 4000, seed=3)
    rays, valid = c.unproject(uv)
    assert valid.float().mean() > 0.5, "most of the image should see the scene"
    assert torch.allclose(rays[valid].norm(dim=-1), torch.ones(()).double(), atol=1e-12)
    if name == "dual_fisheye":
        # the camera sends each point to the lens that sees it most centrally; per lens,
        # every pixel of its circle (up to 95 deg incidence) round-trips
        for which in ("front", "rear"):
            lens = c.lens(which)
            r, ok = lens.unproject(uv)
            back, ok2 = lens.project(r * 2.5, in_image=False)
            assert ok.any() and ok2[ok].all()
            assert (back - uv)[ok].norm(dim=-1).max() < 1e-4
        back_rays, _ = c.unproject(c.project(rays[valid] * 3.0)[0])
        assert (back_rays - rays[valid]).norm(dim=-1).max() < 1e-6
        return
    back, valid2 = c.project(rays * 2.5, in_image=False)
    assert valid2[valid].all()
    assert (back - uv)[valid].norm(dim=-1).max() < 1e-4


@pytest.mark.parametrize("name", ["ucm", "eucm", "double_sphere", "kannala_brandt", "equirectangular"])
def test_project_unproject_ray_round_trip(name):
    c = cam(name)
    P = random_points(4000, seed=5)
    uv, valid = c.project(P, in_image=False)
    rays, ok = c.unproject(uv)
    assert ok[valid].all()
    unit = P / P.norm(dim=-1, keepdim=True)
    assert (rays - unit)[valid].norm(dim=-1).max() < 1e-8


def test_kannala_brandt_beyond_180_degrees():
    # an equidistant lens with a 230 deg field of view, using atan2 (OpenCV's atan stops at 90 deg)
    c = Camera.from_manifest(dict(model="kannala_brandt", width=800, height=800, fx=190.0, fy=190.0,
                                  cx=399.5, cy=399.5, k1=0.01, max_theta=math.radians(115)))
    theta = torch.linspace(0.0, math.radians(114.0), 200, dtype=torch.float64)
    phi = torch.linspace(0.0, 6.0, 200, dtype=torch.float64)
    P = torch.stack([torch.sin(theta) * torch.cos(phi), torch.sin(theta) * torch.sin(phi), torch.cos(theta)], -1)
    uv, valid = c.project(P * 4.0)
    assert valid.all()
    rays, ok = c.unproject(uv)
    assert ok.all() and (rays - P).norm(dim=-1).max() < 1e-9
    back, _ = c.project(rays)
    assert (back - uv).norm(dim=-1).max() < 1e-4
    # a point at 120 deg is outside this lens
    assert not c.project(torch.tensor([[math.sin(2.1), 0.0, math.cos(2.1)]]))[1].any()


def test_dual_fisheye_covers_the_sphere_and_overlaps():
    c = cam("dual_fisheye")
    P = random_points(5000, seed=7)
    uv, valid = c.project(P)
    assert valid.all(), "two 190 deg lenses see every direction"
    rays, ok = c.unproject(uv)
    assert ok.all()
    assert (rays - P / P.norm(dim=-1, keepdim=True)).norm(dim=-1).max() < 1e-8
    # a point slightly behind the front lens plane is seen by the front lens beyond 180 deg
    front = c.lens("front")
    Pc = torch.tensor([[0.0, -math.sin(math.radians(93)), math.cos(math.radians(93))]], dtype=torch.float64)
    P_lens = Pc @ torch.as_tensor(front.optical_from_robot[:3, :3] @ c.mount[:3, :3]).T
    uv_f, ok_f = front.project(P_lens)
    assert ok_f.all() and ((uv_f[0] - torch.tensor([310.0, 321.0])).norm() > 280)


def test_points_behind_a_pinhole_are_invalid():
    c = cam("pinhole")
    uv, valid = c.project(torch.tensor([[0.1, 0.0, -1.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1.0]]))
    assert valid.tolist() == [False, False, True]
    assert torch.isfinite(uv).all()


def test_points_outside_image_or_lens_are_invalid():
    c = Camera.from_manifest(load_camera(MANIFESTS / "realsense_d435i.yaml"))
    _, valid = c.project(torch.tensor([[2.0, 0.0, 1.0]]))  # 63 deg off axis, FoV is 43 deg
    _, valid_any = c.project(torch.tensor([[2.0, 0.0, 1.0]]), in_image=False)
    assert not valid.any() and valid_any.all()
    raw = Camera.from_manifest(load_camera(MANIFESTS / "theta_s_raw.yaml"))
    mask = raw.valid_mask()
    assert mask.shape == (720, 1280)
    assert mask[321, 310] and mask[321, 971] and not mask[0, 0] and not mask[321, 640]
    # the masked area is two circles of radius 290 (clipped by the image top and bottom)
    assert abs(mask.sum().item() - 2 * math.pi * 290 ** 2) / (2 * math.pi * 290 ** 2) < 0.12


# ---------------------------------------------------------------------------- image transforms


def _crop_rotate_resize_pixel(uv, x0, y0, w, h, k, W2, H2):
    u, v = uv[..., 0] - x0, uv[..., 1] - y0
    cw, ch = w, h
    for _ in range(k % 4):
        u, v = ch - 1 - v, u
        cw, ch = ch, cw
    u = (u + 0.5) * W2 / cw - 0.5
    v = (v + 0.5) * H2 / ch - 0.5
    return torch.stack([u, v], -1)


@pytest.mark.parametrize("name", sorted(CAMERAS))
@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_crop_rotate_resize_move_pixels_like_the_image(name, k):
    if name == "equirectangular" and k % 2:
        with pytest.raises(ValueError, match="180"):
            cam(name).rotate90(k)
        return
    c = cam(name).with_mount(geo.make_transform(geo.rpy_to_matrix([0.1, -0.2, 0.3]), [0.2, 0.1, 0.5]))
    x0, y0 = c.width // 7, c.height // 9
    w, h = c.width // 2 + 3, c.height // 2 + 5
    W2, H2 = 97, 61  # anisotropic
    c2 = c.crop(x0, y0, w, h).rotate90(k).resize(W2, H2)
    assert (c2.width, c2.height) == (W2, H2)
    P = random_points(3000, seed=11)
    robot = geo.transform_points(c.mount, P)  # the same world points, seen by both cameras
    uv, valid = c.project(P, in_image=False)
    uv2, valid2 = c2.project_robot(robot, in_image=False)
    expect = _crop_rotate_resize_pixel(uv, x0, y0, w, h, k, W2, H2)
    # far outside the image (a pinhole near 90 deg) pixel values lose absolute precision
    near = (uv2.abs() < 10 * max(W2, H2)).all(dim=-1)
    both = valid & valid2 & near
    assert both.float().mean() > 0.2
    if name == "dual_fisheye":
        # lens choice may differ in the overlap band; compare where the same lens is used
        same = (expect - uv2).norm(dim=-1) < 1e-3
        assert same[both].float().mean() > 0.97
        both = both & same
    else:
        assert (valid == valid2).float().mean() > 0.999
    assert (expect - uv2)[both].norm(dim=-1).max() < 1e-6
    # the manifest of the transformed camera rebuilds it exactly, also through YAML
    c3 = Camera.from_manifest(yaml.safe_load(yaml.safe_dump(c2.to_manifest())))
    uv3, valid3 = c3.project_robot(robot, in_image=False)
    assert torch.equal(valid3, valid2)
    assert (uv3 - uv2)[valid2 & near].norm(dim=-1).max() < 1e-9


def test_official_theta_crop_makes_both_lenses_upright():
    raw = Camera.from_manifest(load_camera(MANIFESTS / "theta_s_raw.yaml"))
    front = raw.crop(310 - 280, 321 - 280, 560, 560).rotate90(1).lens("front")
    rear = raw.crop(971 - 280, 321 - 280, 560, 560).rotate90(-1).lens("rear")
    # upright: the mount of the front lens is the camera's own (no roll), the rear one is yawed by pi
    assert np.allclose(front.to_manifest()["mount"]["rpy"], [0, 0, 0], atol=1e-12)
    assert np.allclose(np.abs(rear.to_manifest()["mount"]["rpy"]), [0, 0, math.pi], atol=1e-12)
    # a point above the camera ahead projects above the centre; one to the left, left of it
    up = torch.tensor([[2.0, 0.0, 0.46 + 1.0]], dtype=torch.float64)
    left = torch.tensor([[2.0, 1.0, 0.46]], dtype=torch.float64)
    (u_up, v_up), (u_l, v_l) = front.project_robot(up)[0][0], front.project_robot(left)[0][0]
    assert v_up < front.cy - 50 and abs(u_up - front.cx) < 1e-6
    assert u_l < front.cx - 50 and abs(v_l - front.cy) < 1e-6
    behind_left = torch.tensor([[-2.0, -1.0, 0.46]], dtype=torch.float64)  # the rear lens's left
    u_bl, v_bl = rear.project_robot(behind_left)[0][0]
    assert u_bl < rear.cx - 50 and abs(v_bl - rear.cy) < 1e-6
    # cropping the dual camera keeps its mount: the Theta's body does not roll
    dual_up = raw.crop(30, 41, 560, 560).rotate90(1)
    assert dual_up.to_manifest()["lens_roll"] == 0.0 and torch.equal(dual_up.mount, raw.mount)


def test_the_two_upright_theta_crops_side_by_side_are_one_dual_fisheye_of_both_lenses():
    """GS lens: both: the front crop turned clockwise beside the rear crop turned counter-clockwise
    is a dual fisheye whose front lens is the front crop's camera and whose rear lens is the rear
    crop's, one image width to the right; both lenses upright."""
    raw = Camera.from_manifest(load_camera(MANIFESTS / "theta_s_raw.yaml"))
    f = raw.crop(310 - 280, 321 - 280, 560, 560).rotate90(1).resize(416, 128)
    r = raw.crop(971 - 280, 321 - 280, 560, 560).rotate90(-1).resize(416, 128)
    both = Camera.side_by_side(f, r)
    assert (both.width, both.height) == (832, 128) and both.side_by_side_split() == 416
    assert both.params["roll_front"] == 0.0 and both.params["roll_rear"] == 0.0
    pts = torch.tensor([[2.0, 0.5, 0.9], [1.0, -1.5, 0.2], [-2.0, 0.7, 0.6], [-0.5, -2.0, 1.2]], dtype=torch.float64)
    uv, ok = both.project_robot(pts)
    assert ok.all() and (uv[:2, 0] < 416).all() and (uv[2:, 0] >= 416).all()  # ahead: left half; behind: right
    for which, img, shift, sel in (("front", f, 0.0, slice(0, 2)), ("rear", r, 416.0, slice(2, 4))):
        uv1, ok1 = img.lens(which).project_robot(pts[sel])
        assert ok1.all() and torch.allclose(uv[sel], uv1 + torch.tensor([shift, 0.0], dtype=torch.float64),
                                             atol=1e-9)
    assert raw.side_by_side_split() == 641  # the raw stream, too, is two lens images side by side
    assert f.side_by_side_split() is None and f.lens("front").side_by_side_split() is None
    with pytest.raises(ValueError, match="fx"):
        Camera.side_by_side(f, r.resize(400, 128))
    with pytest.raises(ValueError, match="dual_fisheye"):
        Camera.side_by_side(f.lens("front"), r)


def test_rotate90_inverse_and_pinhole_tangential():
    c = cam("pinhole")
    back = c.rotate90(1).rotate90(-1)
    for key in ("fx", "fy", "cx", "cy", "p1", "p2"):
        assert math.isclose(back.params[key], c.params[key], abs_tol=1e-12)
    assert torch.allclose(back.mount, c.mount)


# ---------------------------------------------------------------------------- mounts and manifests


@pytest.mark.parametrize("name", ["realsense_d435i", "elp_fisheye", "theta_s_spherical"])
def test_paper_targets_look_ahead_from_their_mount(name):
    d = load_camera(MANIFESTS / f"{name}.yaml")
    assert d["mount"] == {"xyz": [0.2, 0.0, 0.3], "rpy": [0.0, 0.0, 0.0]}
    c = Camera.from_manifest(d)
    assert c.height == 128 and c.width == (256 if name == "theta_s_spherical" else 128)
    # a point 1 m ahead of the camera at its height lands on the principal point
    uv, valid = c.project_robot(torch.tensor([[1.2, 0.0, 0.3]]))
    assert valid.all()
    assert torch.allclose(uv[0], torch.tensor([c.cx, c.cy], dtype=uv.dtype), atol=1e-9)
    # mount is robot-from-optical: the optical z axis is the robot's x axis
    assert torch.allclose(c.mount[:3, 2], torch.tensor([1.0, 0, 0], dtype=torch.float64))
    assert torch.allclose(c.mount[:3, 3], torch.tensor([0.2, 0, 0.3], dtype=torch.float64))


def test_every_camera_manifest_loads_and_round_trips():
    files = sorted(MANIFESTS.glob("*.yaml"))
    names = {f.stem for f in files}
    assert {"realsense_d435i", "elp_fisheye", "theta_s_spherical", "theta_s_raw", "recon_elp_640",
            "kitti_00_cam2", "vizbot_cam"} <= names
    for f in files:
        d = load_camera(f)
        assert d["description"], f"{f.name} must say where its numbers come from"
        c = Camera.from_manifest(d)
        again = Camera.from_manifest(c.to_manifest())
        uv = random_pixels(c, 200)
        r1, v1 = c.unproject(uv)
        r2, v2 = again.unproject(uv)
        assert torch.equal(v1, v2) and torch.allclose(r1, r2, atol=1e-12)
        assert torch.allclose(c.mount, again.mount, atol=1e-12)


def test_pitched_mount_looks_down():
    c = Camera.from_manifest(load_camera(MANIFESTS / "vizbot_cam.yaml"))
    ahead = torch.tensor([[1.25, 0.0, 0.45]], dtype=torch.float64)  # straight ahead at camera height
    uv, _ = c.project_robot(ahead)
    assert uv[0, 1] < c.cy - 5  # pitched down: the horizon moves up in the image


def test_bad_camera_parameters_name_the_key():
    with pytest.raises(ManifestError, match="ellipse"):
        Camera.from_manifest(dict(CAMERAS["learned"], ellipse=[0, 0, -1, 1]))
    with pytest.raises(ManifestError, match="alpha"):
        Camera.from_manifest(dict(CAMERAS["ucm"], alpha=1.5))


# ---------------------------------------------------------------------------- back-projection


def test_backproject_gives_z_depth_points_and_masks():
    c = Camera.from_manifest(load_camera(MANIFESTS / "elp_fisheye.yaml"))
    depth = torch.full((2, 128, 128), 3.0, dtype=torch.float16)
    depth[0, 5, 7] = float("nan")
    depth[0, 6, 7] = 0.0
    depth[1, 9, 9] = -1.0
    pts, valid = backproject(depth, c)
    assert pts.shape == (2, 128, 128, 3) and pts.dtype == torch.float32
    assert not valid[0, 5, 7] and not valid[0, 6, 7] and not valid[1, 9, 9] and valid.sum() == 2 * 128 * 128 - 3
    assert torch.allclose(pts[valid][:, 2], torch.tensor(3.0))
    assert torch.isnan(pts[~valid]).all()
    # the points project back onto their pixels
    uv, ok = c.project(pts[0])
    grid = c.pixel_grid(dtype=torch.float32)
    assert (uv - grid)[valid[0]].norm(dim=-1).max() < 1e-3


def test_backproject_excludes_rays_without_z_depth_and_outside_the_lens():
    raw = Camera.from_manifest(load_camera(MANIFESTS / "theta_s_raw.yaml")).resize(320, 180)
    pts, valid = backproject(np.ones((180, 320), dtype=np.float32), raw)
    rays, lens = raw.ray_grid()
    sign = raw.lens_sign()
    assert sign[90, 77] == 1 and sign[90, 242] == -1  # the front lens left, the rear lens right
    assert (valid == (lens & (rays[..., 2] * sign > 1e-12))).all()
    assert not valid[0, 0]  # outside the lens circles
    assert (lens & ~valid).any()  # rays beyond 90 deg of their lens have no z-depth
    assert valid[90, 242] and pts[90, 242, 2] == -1.0  # rear-lens z-depth is along -z
    # points land back on their pixels
    uv, ok = raw.project(pts[valid])
    assert (uv - raw.pixel_grid(dtype=torch.float32)[valid]).norm(dim=-1).max() < 1e-3
    with pytest.raises(ValueError, match="camera"):
        backproject(torch.ones(10, 10), raw)


# ---------------------------------------------------------------------------- learned camera


def _learned_params(B=2):
    g = torch.Generator().manual_seed(0)
    return {
        "slopes": torch.rand(B, 16, generator=g, dtype=torch.float64),
        "widths": torch.softmax(torch.randn(B, 16, generator=g, dtype=torch.float64), -1),
        "sx": torch.tensor([0.8, 0.6], dtype=torch.float64), "sy": torch.tensor([0.5, 0.7], dtype=torch.float64),
        "ox": torch.tensor([0.02, -0.05], dtype=torch.float64), "oy": torch.tensor([-0.01, 0.03], dtype=torch.float64),
    }


# ---------------------------------------------------------------------------- dtypes and devices


def test_float32_in_float32_out():
    c = cam("kannala_brandt")
    uv, _ = c.project(torch.rand(5, 3) + 0.5)
    rays, _ = c.unproject(uv)
    assert uv.dtype == torch.float32 and rays.dtype == torch.float32


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.parametrize("name", sorted(CAMERAS))
def test_cuda_matches_cpu(name):
    c = cam(name)
    uv = random_pixels(c, 2000)
    r_cpu, v_cpu = c.unproject(uv)
    r_gpu, v_gpu = c.unproject(uv.cuda())
    assert r_gpu.is_cuda and torch.equal(v_gpu.cpu(), v_cpu)
    assert torch.allclose(r_gpu.cpu()[v_cpu], r_cpu[v_cpu], atol=1e-9)
    P = random_points(2000)
    a, va = c.project(P)
    b, vb = c.project(P.cuda())
    assert torch.equal(vb.cpu(), va) and torch.allclose(b.cpu()[va], a[va], atol=1e-7)
    pts, valid = backproject(torch.ones(c.height, c.width, device="cuda"), c)
    assert pts.is_cuda and valid.is_cuda
