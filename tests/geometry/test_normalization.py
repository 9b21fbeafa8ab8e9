"""The world -> cube (or box) -> grid maps."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from perfception.geometry.normalization import Normalization, grid_axes

ROT = Rotation.from_euler("xyz", [10, 50, -30], degrees=True).as_matrix()


def test_a_box_maps_its_corners_onto_the_grid_box_and_back():
    norm = Normalization.box([1.0, -2.0, 0.5], [2.0, 0.5, 1.0], ROT)
    assert norm.radius == 2.0 and np.allclose(norm.aspect, [1.0, 0.25, 0.5]) and not norm.is_cube
    r = 10
    # the box's corner along the turned axes sits on the grid's outer face [-0.5, R - 0.5]
    corner = norm.center + ROT.T @ np.array([2.0, -0.5, 1.0])
    m = norm.world_to_grid(r)
    g = m[:3, :3] @ corner + m[:3, 3]
    np.testing.assert_allclose(g, [r - 0.5, -0.5, r - 0.5], atol=1e-12)
    np.testing.assert_allclose(norm.grid_points_to_world(g[None], r)[0], corner, atol=1e-12)
    # the unit frame stays isotropic: the box's radius is its longest half extent
    np.testing.assert_allclose(norm.to_unit(corner[None])[0], [1.0, -0.25, 0.5], atol=1e-12)


def test_grid_axes_read_back_the_turn_and_the_per_axis_scale():
    norm = Normalization.box(np.zeros(3), [2.0, 0.5, 1.0], ROT)
    rot, scale = grid_axes(norm.world_to_grid(8))
    np.testing.assert_allclose(rot, ROT, atol=1e-12)
    np.testing.assert_allclose(scale, 4.0 / np.array([2.0, 0.5, 1.0]), atol=1e-12)  # voxels per metre: R/2 / r_i
    cube_rot, cube_scale = grid_axes(Normalization(np.zeros(3), 2.0, ROT).world_to_grid(8))
    np.testing.assert_allclose(cube_scale, [2.0, 2.0, 2.0])
    np.testing.assert_allclose(cube_rot, ROT, atol=1e-12)


def test_a_box_round_trips_through_json_and_through_its_two_matrices():
    norm = Normalization.box([0.3, 0.0, -1.0], [0.7, 1.4, 1.0], ROT)
    back = Normalization.from_json(norm.to_json())
    np.testing.assert_allclose(back.world_to_grid(16), norm.world_to_grid(16))
    again = Normalization.from_matrix(norm.world_to_unit).with_grid(norm.world_to_grid(16), 16)
    np.testing.assert_allclose(again.aspect, norm.aspect, atol=1e-12)
    np.testing.assert_allclose(again.world_to_grid(16), norm.world_to_grid(16), atol=1e-12)
    cube = Normalization(np.zeros(3), 1.5)
    assert Normalization.from_matrix(cube.world_to_unit).with_grid(cube.world_to_grid(16), 16).is_cube
    assert Normalization.box(np.zeros(3), [2.0, 2.0, 2.0]).is_cube  # equal half extents are a cube


def test_inconsistent_boxes_are_refused():
    with pytest.raises(ValueError, match="largest is 1"):
        Normalization(np.zeros(3), 1.0, None, np.array([0.5, 0.5, 0.5]))
    with pytest.raises(ValueError, match="3 positive half extents"):
        Normalization.box(np.zeros(3), [1.0, 0.0, 1.0])
    norm = Normalization(np.zeros(3), 1.0)
    sheared = norm.world_to_grid(8)
    sheared[0, 1] = 0.3
    with pytest.raises(ValueError, match="per-axis scale"):
        norm.with_grid(sheared, 8)
