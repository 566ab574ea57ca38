"""Geometry helpers: rotations, rigid transforms, planar poses (numpy and torch alike)."""

import math

import numpy as np
import pytest
import torch

from exaug.pipeline import geometry as geo


def test_rpy_round_trip_and_ros_convention():
    rng = np.random.default_rng(0)
    rpy = np.stack([rng.uniform(-3, 3, 50), rng.uniform(-1.5, 1.5, 50), rng.uniform(-3, 3, 50)], -1)
    R = geo.rpy_to_matrix(rpy)
    assert np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-12)
    assert np.allclose(geo.matrix_to_rpy(R), rpy, atol=1e-10)
    # torch gives the same numbers
    assert np.allclose(geo.matrix_to_rpy(torch.tensor(R)).numpy(), rpy, atol=1e-10)
    # yaw turns x (forward) towards y (left); pitch > 0 turns forward down (REP 103)
    assert np.allclose(geo.rpy_to_matrix([0, 0, math.pi / 2]) @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    assert (geo.rpy_to_matrix([0, 0.3, 0]) @ [1, 0, 0])[2] < 0


def test_gimbal_lock_keeps_the_rotation():
    for pitch in (math.pi / 2, -math.pi / 2):
        R = geo.rpy_to_matrix([0.4, pitch, -1.1])
        assert np.allclose(geo.rpy_to_matrix(geo.matrix_to_rpy(R)), R, atol=1e-9)


def test_body_from_optical_axes():
    B = geo.BODY_FROM_OPTICAL
    assert np.allclose(B @ [0, 0, 1], [1, 0, 0])  # optical forward = body forward
    assert np.allclose(B @ [1, 0, 0], [0, -1, 0])  # optical right = body -left
    assert np.allclose(B @ [0, 1, 0], [0, 0, -1])  # optical down = body -up
    assert np.isclose(np.linalg.det(B), 1.0)


def test_transforms_invert_and_batch():
    rng = np.random.default_rng(1)
    R = geo.rpy_to_matrix(rng.normal(size=(4, 3)))
    t = rng.normal(size=(4, 3))
    T = geo.make_transform(R, t)
    assert T.shape == (4, 4, 4)
    assert np.allclose(geo.invert_transform(T) @ T, np.eye(4), atol=1e-12)
    pts = rng.normal(size=(4, 5, 6, 3))
    out = geo.transform_points(T, pts)
    assert out.shape == pts.shape
    ref = np.einsum("bij,bhwj->bhwi", R, pts) + t[:, None, None]
    assert np.allclose(out, ref)
    # torch, float32 points keep their dtype; a single transform applies to every point
    pt = torch.tensor(pts, dtype=torch.float32)
    o1 = geo.transform_points(torch.tensor(T[0]), pt)
    assert o1.dtype == torch.float32
    assert np.allclose(o1.numpy(), pts @ R[0].T + t[0], atol=1e-5)
    with pytest.raises(ValueError):
        geo.transform_points(T, rng.normal(size=(3, 5, 3)))


def test_se2_relative_compose_inverse():
    rng = np.random.default_rng(2)
    a = np.concatenate([rng.normal(size=(10, 2)), rng.uniform(-3, 3, (10, 1))], -1)
    b = np.concatenate([rng.normal(size=(10, 2)), rng.uniform(-3, 3, (10, 1))], -1)
    rel = geo.se2_relative(a, b)
    assert np.allclose(geo.se2_compose(a, rel), np.concatenate([b[:, :2], geo.wrap_angle(b[:, 2:])], -1))
    assert np.allclose(geo.se2_compose(a, geo.se2_inverse(a)), 0, atol=1e-12)
    # a goal 1 m ahead of a robot facing +y is at (1, 0) in the robot frame
    assert np.allclose(geo.se2_relative([2, 3, math.pi / 2], [2, 4, math.pi / 2]), [1, 0, 0], atol=1e-12)
    # matrices agree with composition, and torch with numpy
    Ma, Mb = geo.se2_to_matrix(a), geo.se2_to_matrix(rel)
    assert np.allclose(Ma @ Mb, geo.se2_to_matrix(b), atol=1e-12)
    rt = geo.se2_relative(torch.tensor(a), torch.tensor(b))
    assert np.allclose(rt.numpy(), rel)
    M = geo.se2_to_matrix(torch.tensor(a), z=torch.arange(10.0, dtype=torch.float64))
    assert M.shape == (10, 4, 4) and np.allclose(M[:, 2, 3].numpy(), np.arange(10))


def test_wrap_angle_range():
    a = geo.wrap_angle(np.linspace(-20, 20, 1001))
    assert a.min() >= -math.pi and a.max() < math.pi
