import numpy as np
import pytest

from findernet.apps.dem import save_dem_png
from findernet.canonical import canonicalize
from findernet.config import CanonicalConfig, DEMConfig
from findernet.dem import DEM, cell_indices, check_dem, dem_from_points, rasterize
from findernet.errors import ConfigError, InvalidScanError
from scenes import synthetic_scene


def _naive_dem(points, config):
    grid = np.zeros((config.size, config.size), np.float32)
    for x, y, z in points[:, :3]:
        row = int(np.floor((x + config.radius) / config.resolution))
        col = int(np.floor((y + config.radius) / config.resolution))
        if 0 <= row < config.size and 0 <= col < config.size:
            grid[row, col] = max(grid[row, col], min(max(z, 0.0), config.max_height))
    return grid


def test_grid_convention():
    rows, cols, inside = cell_indices(np.array([[0.0, 0.0], [24.95, -24.95], [25.0, 0.0], [-0.05, 0.05]]), 500, 0.1)
    assert (rows[0], cols[0]) == (250, 250)
    assert (rows[1], cols[1]) == (499, 0)
    assert not inside[2]
    assert (rows[3], cols[3]) == (249, 250)


def test_plane_dem_matches_a_naive_loop():
    canonical = canonicalize(synthetic_scene())
    config = DEMConfig(size=100, resolution=0.5, height_reference="plane")
    np.testing.assert_allclose(rasterize(canonical, config).heights, _naive_dem(canonical.points, config), atol=1e-6)


def test_box_heights_on_flat_and_sloped_ground():
    for slope in (0.0, 0.08):
        canonical = canonicalize(synthetic_scene(slope=slope))
        local = rasterize(canonical, DEMConfig(height_reference="local")).heights
        # the 4 m box at (-6, -9): its cell heights are measured from the ground beneath it
        row, col = int((-6 + 25) / 0.1), int((-9 + 25) / 0.1)
        assert local[row - 5 : row + 5, col - 5 : col + 5].max() == pytest.approx(4.0, abs=0.35)
        far_ground = local[:20, :20]
        assert far_ground.max() < 0.3  # sloped ground far from the sensor stays near zero


def test_undulating_ground_rises_in_the_single_plane_dem_but_not_the_local_one():
    # a bowl this deep (7 m at the corners) leaves 7 % of the cloud on the plane near the sensor: ambiguous, so
    # levelled here without the refusal
    canonical = canonicalize(synthetic_scene(bowl=0.004, n_ground=60000), CanonicalConfig(refuse_ambiguous=False))
    plane = rasterize(canonical, DEMConfig(height_reference="plane")).heights
    local = rasterize(canonical, DEMConfig(height_reference="local")).heights
    # 22 m out the bowl's ground is ~1.9 m above the plane fitted near the sensor
    assert plane[470:, 240:260].max() > 1.0
    assert local[470:, 240:260].max() < 0.45


def test_dem_of_real_kitti(kitti_scan, tmp_path):
    canonical, dem = dem_from_points(kitti_scan)
    assert dem.heights.shape == (500, 500) and dem.heights.dtype == np.float32
    assert 0.02 < dem.occupancy < 0.5
    png = save_dem_png(dem, tmp_path / "dem.png")
    assert png.stat().st_size > 1000
    np.testing.assert_array_equal(np.load(tmp_path / "dem.npy"), dem.heights)


def test_bad_configs_and_shapes():
    with pytest.raises(ConfigError):
        DEMConfig(size=501)
    with pytest.raises(ConfigError):
        DEMConfig(height_reference="sky")
    with pytest.raises(ConfigError):
        DEMConfig.from_dict({"cells": 3})
    with pytest.raises(InvalidScanError, match="200x200"):
        check_dem(np.zeros((500, 500)), 200)
    with pytest.raises(InvalidScanError, match="NaN"):
        check_dem(np.full((8, 8), np.nan), 8)
    assert DEM(np.zeros((8, 8), np.float32), 0.5).radius == 2.0
