"""Signed distance field: analytic distances, numpy/torch agreement, gradients, patches."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from underground_ros.core.mapping.sdf import SignedDistanceField, patch_offsets
from underground_ros.core.mapping.sdf_torch import TorchSdf
from underground_ros.core.mapping.voxels import VoxelGrid, map_frame_axes

RES = 0.1


def _grid_from_function(inside_rock, lower, upper, resolution=RES) -> VoxelGrid:
    xs, ys, zs = map_frame_axes(lower, upper, resolution)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    occupied = inside_rock(X, Y, Z)
    return VoxelGrid(occupied=occupied, origin=np.array([xs[0], ys[0], zs[0]]), resolution=resolution)


def _room(X, Y, Z, half=3.0):
    return (np.abs(X) > half) | (np.abs(Y) > half) | (np.abs(Z) > half)


def test_box_room_matches_analytic_distance_within_one_voxel():
    grid = _grid_from_function(_room, [-3.5] * 3, [3.5] * 3)
    sdf = SignedDistanceField.from_grid(grid)
    rng = np.random.default_rng(1)
    points = rng.uniform(-2.9, 2.9, size=(2000, 3))
    expected = 3.0 - np.abs(points).max(axis=1)
    assert np.max(np.abs(sdf.query(points) - expected)) <= RES


def test_cylinder_pillar_matches_analytic_distance_within_one_voxel():
    radius = 1.0

    def rock(X, Y, Z):
        return _room(X, Y, Z, half=4.0) | (np.hypot(X, Y) < radius)

    grid = _grid_from_function(rock, [-4.5] * 3, [4.5] * 3)
    sdf = SignedDistanceField.from_grid(grid)
    rng = np.random.default_rng(2)
    points = rng.uniform(-2.5, 2.5, size=(4000, 3))
    points[:, 2] = rng.uniform(-1, 1, size=4000)
    expected = np.hypot(points[:, 0], points[:, 1]) - radius
    keep = np.abs(expected) < 1.4  # nearer the pillar than the walls
    assert np.max(np.abs(sdf.query(points[keep]) - expected[keep])) <= RES
    # inside the pillar the sign is negative
    assert np.all(sdf.query(points[expected < -0.2]) < 0)


def test_sphere_obstacle_sign_and_magnitude():
    def rock(X, Y, Z):
        return _room(X, Y, Z, half=4.0) | (np.sqrt(X**2 + Y**2 + Z**2) < 1.5)

    sdf = SignedDistanceField.from_grid(_grid_from_function(rock, [-4.5] * 3, [4.5] * 3))
    directions = np.random.default_rng(3).normal(size=(500, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    for distance in (-0.8, 0.5, 1.0):  # radius 2.5 keeps the walls (4 m) farther
        points = directions * (1.5 + distance)
        assert np.max(np.abs(sdf.query(points) - distance)) <= RES


@pytest.fixture(scope="module")
def pillar_field() -> SignedDistanceField:
    def rock(X, Y, Z):
        return _room(X, Y, Z, half=2.0) | (np.hypot(X - 0.3, Z) < 0.6)

    return SignedDistanceField.from_grid(_grid_from_function(rock, [-2.4] * 3, [2.4] * 3, resolution=0.2))


def test_numpy_gradient_matches_finite_differences(pillar_field):
    rng = np.random.default_rng(4)
    points = rng.uniform(-2.2, 2.2, size=(500, 3))
    _, gradient = pillar_field.query_with_gradient(points)
    step = 1e-6
    numeric = np.stack(
        [(pillar_field.query(points + step * e) - pillar_field.query(points - step * e)) / (2 * step) for e in np.eye(3)],
        axis=-1,
    )
    # the trilinear interpolant has kinks on cell faces; almost all random points avoid them
    close = np.all(np.abs(numeric - gradient) < 1e-5, axis=1)
    assert close.mean() > 0.99


def test_torch_matches_numpy_and_autograd_matches_analytic_gradient(pillar_field):
    rng = np.random.default_rng(5)
    points = rng.uniform(-3.0, 3.0, size=(2000, 3))  # some outside the grid
    distance, gradient = pillar_field.query_with_gradient(points)
    field = TorchSdf(pillar_field, torch.float64)
    tensor = torch.tensor(points, requires_grad=True)
    torch_distance, torch_gradient = field.query_with_gradient(tensor)
    np.testing.assert_allclose(torch_distance.detach().numpy(), distance, atol=1e-12)
    np.testing.assert_allclose(torch_gradient.detach().numpy(), gradient, atol=1e-12)
    np.testing.assert_allclose(field.query(tensor).detach().numpy(), distance, atol=1e-12)
    torch_distance.sum().backward()
    np.testing.assert_allclose(tensor.grad.numpy(), gradient, atol=1e-12)


def test_torch_float32_and_leading_dimensions(pillar_field):
    field = TorchSdf(pillar_field, torch.float32)
    points = torch.rand(4, 7, 3) * 4 - 2
    values = field.query(points)
    assert values.shape == (4, 7) and values.dtype == torch.float32
    np.testing.assert_allclose(values.numpy(), pillar_field.query(points.double().numpy()), atol=1e-5)


def test_outside_the_grid_is_rock_and_keeps_falling(pillar_field):
    far = np.array([[10.0, 0.0, 0.0], [20.0, 0.0, 0.0]])
    values = pillar_field.query(far)
    assert values[0] < 0 and values[1] < values[0] - 9.0


def test_local_patch_samples_the_field_around_the_centre(pillar_field):
    center = np.array([-1.0, 0.5, 0.2])
    patch = pillar_field.local_patch(center, size_m=2.0, points_per_axis=4)
    assert patch.shape == (4, 4, 4)
    np.testing.assert_allclose(patch, pillar_field.query(center + patch_offsets(2.0, 4)), atol=1e-6)
    batched = TorchSdf(pillar_field).patches(torch.tensor(np.stack([center, center])), 2.0, 4)
    np.testing.assert_allclose(batched[1].numpy(), patch, atol=1e-5)


def test_dilated_occupancy_grows_rock_by_the_radius(pillar_field):
    dilated = pillar_field.dilated_occupancy(0.25)
    assert dilated.sum() > (pillar_field.values <= 0).sum()
    assert np.all(dilated[pillar_field.values <= 0])


@pytest.mark.parametrize("open_border", [False, True])
def test_transform_matches_scipy_reference(open_border):
    from scipy import ndimage

    from underground_ros.core.mapping.sdf import signed_distance_transform

    occupied = np.random.default_rng(7).random((30, 40, 20)) < 0.3
    for axis in range(3):
        index = [slice(None)] * 3
        for end in (0, -1):
            index[axis] = end
            occupied[tuple(index)] = True
    if open_border:  # a free voxel on the border: the outside still counts as rock
        occupied[0, 10, 10] = False
    padded = np.pad(occupied, 1, constant_values=True)
    outside = ndimage.distance_transform_edt(~padded, sampling=0.2)[1:-1, 1:-1, 1:-1] - 0.1
    inside = 0.1 - ndimage.distance_transform_edt(occupied, sampling=0.2)
    reference = np.where(occupied, inside, outside)
    np.testing.assert_allclose(signed_distance_transform(occupied, 0.2), reference, atol=1e-5)
