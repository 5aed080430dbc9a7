"""Loop closure: known SE(3) recovered from DEMs (and GICP), partial overlap, verification, typed errors."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from findernet.closure import (
    ClosureConfig,
    DemReference,
    close,
    close_inputs,
    close_scans,
    compose,
    fourier_mellin_yaw,
    prepare_cloud,
    prepare_scan,
    register_dems,
    rotate_dem,
    undo_decoder_offset,
)
from findernet.config import DEMConfig
from findernet.dem import rasterize
from findernet.errors import ClosureError, ConfigError, InvalidScanError
from findernet.geometry import pose_error, relative_pose, rpy_matrix, se3, se3_inverse, transform_points, wrap_angle

KITTI = Path("/work/shared/data/kitti00_head")
GRID = DEMConfig(size=200, resolution=0.25)
DEM_TARGET = (0.5, 2.0)  # m, deg (issue 6)
ICP_TARGET = (0.10, 0.3)


def synthetic_world(seed: int, extent: float = 45.0) -> np.ndarray:
    """A street-like scene: flat ground, building walls, poles and parked cars (world frame, ground z = 0)."""
    rng = np.random.default_rng(seed)
    n = 60000
    r = np.exp(rng.uniform(0.0, np.log(extent), n))
    phi = rng.uniform(0, 2 * np.pi, n)
    parts = [np.c_[r * np.cos(phi), r * np.sin(phi), np.zeros(n)]]
    for _ in range(22):  # walls of box buildings
        cx, cy = rng.uniform(-extent, extent, 2)
        if np.hypot(cx, cy) < 8:
            continue
        w, d, h = rng.uniform(3, 12, 3)
        m = int(20 * (w + d) * h)
        u, z, side = rng.uniform(-0.5, 0.5, m), rng.uniform(0, h, m), rng.integers(0, 4, m)
        x = np.where(side < 2, u * w, np.where(side == 2, 0.5, -0.5) * w)
        y = np.where(side < 2, np.where(side == 0, 0.5, -0.5) * d, u * d)
        c, s = np.cos(a := rng.uniform(0, np.pi)), np.sin(a)
        parts.append(np.c_[cx + c * x - s * y, cy + s * x + c * y, z])
    for _ in range(40):  # poles and trunks
        cx, cy = rng.uniform(-extent, extent, 2)
        a = rng.uniform(0, 2 * np.pi, 200)
        parts.append(np.c_[cx + 0.15 * np.cos(a), cy + 0.15 * np.sin(a), rng.uniform(0, rng.uniform(2, 8), 200)])
    for _ in range(20):  # parked cars: box surfaces
        cx, cy = rng.uniform(-extent, extent, 2)
        p = rng.uniform(-0.5, 0.5, (800, 3)) * (4.5, 1.8, 1.5)
        k = rng.integers(0, 3, 800)
        p[np.arange(800), k] = np.sign(p[np.arange(800), k]) * np.array([2.25, 0.9, 0.75])[k]
        c, s = np.cos(a := rng.uniform(0, np.pi)), np.sin(a)
        parts.append(np.c_[cx + c * p[:, 0] - s * p[:, 1], cy + s * p[:, 0] + c * p[:, 1], p[:, 2] + 0.95])
    return np.concatenate(parts)


def observe(world: np.ndarray, pose: np.ndarray, seed: int, max_range: float = 40.0, fov_deg: float = 360.0):
    """World points seen from a sensor pose (world <- sensor), in the sensor frame: subsampled, noisy."""
    rng = np.random.default_rng(seed)
    local = (world - pose[:3, 3]) @ pose[:3, :3]
    keep = (np.linalg.norm(local, axis=1) < max_range) & (rng.random(len(local)) < 0.7)
    if fov_deg < 360:
        keep &= np.abs(np.degrees(np.arctan2(local[:, 1], local[:, 0]))) < fov_deg / 2
    local = local[keep] + rng.normal(0, 0.01, (int(keep.sum()), 3))
    return np.c_[local, np.zeros(len(local))].astype(np.float32)


@pytest.fixture(scope="module")
def world():
    return synthetic_world(0)


POSE_A = se3(rpy_matrix(0.0, 0.0, 0.3), [0.0, 0.0, 1.73])


def sensor_pose(roll_deg, pitch_deg, yaw_deg, x, y):
    return se3(rpy_matrix(np.radians(roll_deg), np.radians(pitch_deg), 0.3 + np.radians(yaw_deg)), [x, y, 1.73])


@pytest.mark.parametrize(
    "roll, pitch, yaw, x, y",
    [
        (30, -30, 180, 2.5, -1.5),  # opposite-direction revisit, strongly tilted sensor
        (-30, 30, 90, -1.0, 3.0),
        (10, 20, -143, 3.0, 2.0),
        (0, 0, 12, -2.0, -0.5),
    ],
)
def test_known_se3_recovered_on_synthetic_scene(world, roll, pitch, yaw, x, y):
    pose_b = sensor_pose(roll, pitch, yaw, x, y)
    truth = relative_pose(POSE_A, pose_b)
    closure = close_scans(observe(world, POSE_A, 1), observe(world, pose_b, 2), dem_config=GRID)
    dem_m, dem_deg = pose_error(closure.T_dem, truth)
    icp_m, icp_deg = pose_error(closure.T, truth)
    assert dem_m <= DEM_TARGET[0] and dem_deg <= DEM_TARGET[1], (dem_m, dem_deg)
    assert icp_m <= ICP_TARGET[0] and icp_deg <= ICP_TARGET[1], (icp_m, icp_deg)
    assert closure.stage == "icp" and closure.accepted and closure.fitness > 0.8


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI frames not available")
def test_known_se3_recovered_on_kitti_scan():
    """A real HDL-64 scan against a differently subsampled copy moved by 180 deg yaw, +-30 deg tilt, metres."""
    from findernet.io import read_scan

    scan = read_scan(KITTI / "velodyne" / "000000.bin")
    truth = se3(rpy_matrix(np.radians(30), np.radians(-30), np.radians(180)), [2.0, -3.0, 0.4])
    rng = np.random.default_rng(0)
    scan_b = transform_points(se3_inverse(truth), scan[rng.random(len(scan)) < 0.6])
    scan_a = scan[rng.random(len(scan)) < 0.6]
    closure = close_scans(scan_a, scan_b, dem_config=GRID)
    dem_m, dem_deg = pose_error(closure.T_dem, truth)
    icp_m, icp_deg = pose_error(closure.T, truth)
    assert dem_m <= DEM_TARGET[0] and dem_deg <= DEM_TARGET[1], (dem_m, dem_deg)
    assert icp_m <= ICP_TARGET[0] and icp_deg <= ICP_TARGET[1], (icp_m, icp_deg)
    assert closure.accepted


def test_dem_registration_convention_rows_are_x():
    """A DEM rotated/shifted by a known planar motion is registered back exactly (array API)."""
    rng = np.random.default_rng(3)
    heights = np.zeros((120, 120))
    for _ in range(40):
        r, c = rng.integers(10, 110, 2)
        heights[r : r + rng.integers(2, 8), c : c + rng.integers(2, 8)] = rng.uniform(0.5, 5)
    yaw, shift = np.radians(123.0), np.array([3.4, -5.7])  # cells: +3.4 rows = +x, -5.7 cols = -y
    # b(q) = a(Rz(yaw) q + shift): scan b taken from a frame rotated by yaw and displaced by shift
    moved = rotate_dem(heights, -yaw, -rotate_vector(-yaw, shift))
    registration = register_dems(heights, moved, resolution=0.5)
    assert abs(np.degrees(wrap_angle(registration.yaw - yaw))) < 0.3
    np.testing.assert_allclose(registration.translation, shift * 0.5, atol=0.1)


def test_decoder_offset_is_undone_on_an_opposite_direction_pair():
    """Both DEMs displaced by the same offset in their own frames (as a decoder does) register with an
    error (I - R) offset, 2 x offset for a 180-degree revisit; undo_decoder_offset removes it."""
    from scipy.ndimage import shift as displace

    rng = np.random.default_rng(5)
    heights = np.zeros((160, 160))
    for _ in range(60):
        r, c = rng.integers(20, 140, 2)
        heights[r : r + rng.integers(2, 8), c : c + rng.integers(2, 8)] = rng.uniform(0.5, 5)
    yaw, shift = np.radians(178.0), np.array([2.5, -3.0])
    moved = rotate_dem(heights, -yaw, -rotate_vector(-yaw, shift))
    offset = (1.0, -2.0)  # cells (whole ones: a fractional bilinear shift also blurs)
    decoded = [displace(dem, offset, order=1) for dem in (heights, moved)]
    config = ClosureConfig(icp=False)
    raw = register_dems(heights, moved, 0.5, config=config)
    biased = register_dems(*decoded, 0.5, config=config)
    assert np.linalg.norm(biased.translation - raw.translation) > 1.5  # 2 x 2.24 cells x 0.5 m for a 180-degree pair
    fixed = undo_decoder_offset(biased, offset, 0.5)
    np.testing.assert_allclose(fixed.translation, raw.translation, atol=0.1)
    assert fixed.yaw == biased.yaw and fixed.fitness == biased.fitness


def rotate_vector(angle: float, v: np.ndarray) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def test_compose_gives_relative_pose_of_sensor_frames():
    """inv(C_a) . planar . C_b equals relative_pose(pose_a, pose_b) when both grounds are the same plane."""

    class Levelled:
        def __init__(self, pose):  # sensor pose on flat ground: canonical = ground under sensor, same yaw
            roll, pitch = np.radians(pose[0]), np.radians(pose[1])
            self.transform = se3(rpy_matrix(roll, pitch, 0.0), [0.0, 0.0, 1.7])
            self.world = se3(rpy_matrix(0, 0, np.radians(pose[2])), [pose[3], pose[4], 0.0]) @ self.transform
            self.canonical_pose = se3(rpy_matrix(0, 0, np.radians(pose[2])), [pose[3], pose[4], 0.0])

    a, b = Levelled((12, -7, 40, 1.0, 2.0)), Levelled((-25, 30, 220, -3.0, 0.5))
    planar = se3_inverse(a.canonical_pose) @ b.canonical_pose
    assert np.allclose(compose(a, b, planar), relative_pose(a.world, b.world), atol=1e-9)


def test_fourier_mellin_respects_the_yaw_prior(world):
    from findernet.dem import dem_from_points

    pose_b = sensor_pose(0, 0, 70, 1.0, 1.0)
    _, dem_a = dem_from_points(observe(world, POSE_A, 1), GRID)
    _, dem_b = dem_from_points(observe(world, pose_b, 2), GRID)
    config = ClosureConfig(yaw_window_deg=20.0)
    spectra = [np.fft.rfft2(d.heights * np.outer(np.hanning(200), np.hanning(200))) for d in (dem_a, dem_b)]
    free = fourier_mellin_yaw(*spectra, config)
    assert abs(np.degrees(wrap_angle(2 * (free - np.radians(70)))) / 2) < 1.0
    guided = fourier_mellin_yaw(*spectra, config, prior=np.radians(70 + 180 + 5))  # prior is modulo 180 deg
    assert abs(np.degrees(wrap_angle(2 * (guided - np.radians(70)))) / 2) < 1.0
    wrong = fourier_mellin_yaw(*spectra, config, prior=np.radians(0))
    assert abs(np.degrees(wrap_angle(2 * wrong)) / 2) <= config.yaw_window_deg + 0.5


def test_a_yaw_prior_is_the_registrations_yaw_unless_a_window_is_searched(world):
    """yaw_window_deg 0 (the default) takes the DYT's yaw and registers the shift alone; a window lets the
    Fourier-Mellin yaw move within it and the phase correlation pick the half-turn."""
    from findernet.dem import dem_from_points

    pose_b = sensor_pose(0, 0, 70, 1.0, 1.0)
    _, dem_a = dem_from_points(observe(world, POSE_A, 1), GRID)
    _, dem_b = dem_from_points(observe(world, pose_b, 2), GRID)
    truth = relative_pose(POSE_A, pose_b)
    prior = np.radians(70.5)
    trusted = register_dems(dem_a, dem_b, yaw_prior=prior)
    assert trusted.yaw == pytest.approx(prior)
    assert np.linalg.norm(trusted.translation - truth[:2, 3]) < 0.5 and trusted.fitness > 0.5
    searched = register_dems(dem_a, dem_b, yaw_prior=prior, config=ClosureConfig(yaw_window_deg=20.0))
    assert abs(np.degrees(wrap_angle(searched.yaw - np.radians(70)))) < 1.0
    flipped = register_dems(dem_a, dem_b, yaw_prior=prior + np.pi, config=ClosureConfig(yaw_window_deg=20.0))
    assert abs(np.degrees(wrap_angle(flipped.yaw - np.radians(70)))) < 1.0  # the half-turn test undoes the flip
    with pytest.raises(ConfigError):
        ClosureConfig(yaw_window_deg=-1.0)


def test_reference_registration_equals_the_reference_formulas(world):
    """DemReference (detection's query registered to many candidates) shortcuts two steps: the half-turned
    candidate's spectrum from the conjugate, the log-polar spectrum by a sparse sampler. Both equal the direct
    computation, and every candidate registers as register_dems registers it."""
    from scipy import ndimage

    from findernet.closure import registration
    from findernet.dem import dem_from_points

    _, dem_a = dem_from_points(observe(world, POSE_A, 1), GRID)
    dems = [dem_from_points(observe(world, sensor_pose(0, 0, yaw, 1.0, -2.0), 2), GRID)[1] for yaw in (20, 160)]
    heights = dems[0].heights.astype(np.float64)
    spectrum = registration._spectrum(heights)
    half_turned = registration._spectrum(heights[::-1, ::-1])  # float32 spectra
    assert np.allclose(registration._half_turned(spectrum), half_turned, rtol=1e-5, atol=1e-3)
    config = ClosureConfig()
    sampler, shape = registration._polar_sampler(200, config.angle_bins, (0.1, 0.2))
    bins = shape[1]
    radii = np.linspace(0.1 * 100, 0.2 * 100, bins)
    angles = np.arange(config.angle_bins) * np.pi / config.angle_bins
    coords = np.stack([100 + np.cos(angles)[:, None] * radii, np.sin(angles)[:, None] * radii])
    magnitude = np.log1p(np.abs(np.fft.fftshift(spectrum, axes=0)))
    direct = ndimage.map_coordinates(magnitude, coords, order=1)
    assert np.allclose((sampler @ np.log1p(np.abs(spectrum)).ravel()).reshape(shape), direct, atol=1e-5)
    config = ClosureConfig(yaw_window_deg=20.0)  # the Fourier-Mellin search around the prior
    reference = DemReference(dem_a, config)
    for dem in dems:
        one, many = register_dems(dem_a, dem, yaw_prior=0.3, config=config), reference.register(dem, yaw_prior=0.3)
        assert np.allclose([one.yaw, *one.translation, one.fitness, one.psr], [many.yaw, *many.translation,
                           many.fitness, many.psr])  # fmt: skip


@pytest.mark.parametrize("yaw, shift", [(0.7, (3.3, -7.1)), (0.0, (2.5, -1.5)), (np.pi / 2, (0.5, 0.0))])
def test_rotate_dem_equals_scipy_map_coordinates(yaw, shift):
    """Bilinear and nearest-cell resampling as scipy's constant mode does them, to float32 rounding: a source
    point half-way between two cells (exact ties in the last two cases) takes either cell's height."""
    from scipy import ndimage

    heights = np.random.default_rng(0).random((200, 200))
    centre = 99.5
    rows, cols = np.meshgrid(np.arange(200) - centre - shift[0], np.arange(200) - centre - shift[1], indexing="ij")
    coords = np.stack(
        [centre + np.cos(yaw) * rows + np.sin(yaw) * cols, centre - np.sin(yaw) * rows + np.cos(yaw) * cols]
    )
    for fill in (0.0, -1.0):
        expected = ndimage.map_coordinates(heights, coords, order=1, mode="constant", cval=fill)
        assert np.allclose(rotate_dem(heights, yaw, shift, fill, order=1), expected, rtol=0, atol=1e-4)
    nearest = rotate_dem(heights, yaw, shift, -1.0, order=0)
    tie = (np.abs(coords - np.round(coords)) > 0.5 - 1e-4).any(axis=0)
    edge = ((np.abs(coords) < 1e-4) | (np.abs(coords - 199) < 1e-4)).any(axis=0)  # float32 decides in or out
    expected = ndimage.map_coordinates(heights, coords, order=0, mode="constant", cval=-1.0).astype(np.float32)
    assert np.array_equal(nearest[~tie & ~edge], expected[~tie & ~edge])
    low, high = np.floor(coords + 0.5 - 2e-4).astype(int), np.floor(coords + 0.5 + 2e-4).astype(int)
    inner = tie & ~edge & (low >= 0).all(axis=0) & (high <= 199).all(axis=0)
    either = np.zeros(inner.sum(), dtype=bool)  # a tie rounded down or up along each axis
    for rows in (low[0], high[0]):
        for cols in (low[1], high[1]):
            either |= nearest[inner] == heights[rows[inner], cols[inner]].astype(np.float32)
    assert either.all()
    with pytest.raises(ValueError, match="order"):
        rotate_dem(heights, yaw, shift, order=3)


def test_partial_overlap_degrades_gracefully(world):
    """Narrower fields of view of scan b: never a confident wrong pose; half the view still closes."""
    pose_b = sensor_pose(5, -5, 160, 3.0, 1.0)
    truth = relative_pose(POSE_A, pose_b)
    scan_a = observe(world, POSE_A, 1)
    results = {}
    for fov in (180, 90, 30):
        closure = close_scans(scan_a, observe(world, pose_b, 2, fov_deg=fov), dem_config=GRID)
        error = pose_error(closure.T, truth)
        results[fov] = (closure.accepted, error, closure.fitness)
        if closure.accepted:
            assert error[0] < 2.0 and error[1] < 5.0, (fov, error)
    accepted, (dem_m, dem_deg), _ = results[180]
    assert accepted and dem_m < ICP_TARGET[0] and dem_deg < ICP_TARGET[1], results


def test_unrelated_scans_are_rejected(world):
    other = synthetic_world(7)
    a = prepare_scan(observe(world, POSE_A, 1), config=ClosureConfig(), dem_config=GRID)
    b = prepare_scan(observe(other, POSE_A, 2), config=ClosureConfig(), dem_config=GRID)
    refined = close_inputs(a, b)
    dem_only = close_inputs(a, b, config=ClosureConfig(icp=False))
    assert not refined.accepted and refined.fitness < ClosureConfig().min_icp_fitness
    assert not dem_only.accepted


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI frames not available")
def test_mirrored_kitti_scan_is_rejected_but_neighbour_frame_accepted():
    """A mirror image has the same statistics as a real street but no rigid alignment; frame 3 is 2-3 m on."""
    from findernet.io import read_scan

    scan = read_scan(KITTI / "velodyne" / "000000.bin")
    mirrored = scan * np.array([1, -1, 1, 1], dtype=np.float32)
    a = prepare_scan(scan, dem_config=GRID)
    assert not close_inputs(a, prepare_scan(mirrored, dem_config=GRID)).accepted
    assert close_inputs(a, prepare_scan(read_scan(KITTI / "velodyne" / "000003.bin"), dem_config=GRID)).accepted


def pooling_autoencoder(model):
    """Hand-set the Table 4 autoencoder to a known lossy code: latent = 4 x 4 max-pool of the DEM,
    decoded = that upsampled (a 1 m DEM), so decoded-DEM closure is tested without trained weights."""
    import torch

    encoder, decoder = model.autoencoder.encoder, model.autoencoder.decoder
    with torch.no_grad():
        for layer in (encoder[0], encoder[3], decoder[0], decoder[2]):
            layer.weight.zero_()
            layer.bias.zero_()
        encoder[0].weight[0, 0, 1, 1] = 1.0
        encoder[3].weight[0, 0, 1, 1] = 1.0
        decoder[0].weight[0, 0] = 1.0
        decoder[2].weight[0, 0] = 1.0
    return model


def test_closure_on_decoded_dems_with_dyt_prior(world):
    """With a model, closure runs on the decoded DEMs with DYT's yaw as the prior; GICP then polishes it."""
    torch = pytest.importorskip("torch")
    from findernet.models import FinderNet, ModelConfig

    torch.manual_seed(0)
    model = pooling_autoencoder(FinderNet(ModelConfig.cpu()).eval())
    config = ClosureConfig()
    pose_b = sensor_pose(0, 0, 150, 2.0, 1.0)
    truth = relative_pose(POSE_A, pose_b)
    a = prepare_scan(observe(world, POSE_A, 1), model, config)
    b = prepare_scan(observe(world, pose_b, 2), model, config)
    assert a.heights.shape == (200, 200) and tuple(a.latent.shape) == (1, 4, 50, 50) and a.decoded
    raw = rasterize(a.canonical, GRID).heights
    assert np.abs(a.heights - raw).max() > 0.5  # really the decoded (1 m, blocky) DEM, not the raw one
    closure = close_inputs(a, b, model, config)
    assert closure.yaw_prior is not None and closure.yaw == pytest.approx(float(wrap_angle(closure.yaw_prior)))
    dem_m, dem_deg = pose_error(closure.T_dem, truth)
    assert dem_m <= 1.0 and dem_deg <= 3.0, (dem_m, dem_deg)  # a 4 x 4 max-pool code carries ~1 m detail
    icp_m, icp_deg = pose_error(closure.T, truth)
    assert icp_m <= ICP_TARGET[0] and icp_deg <= ICP_TARGET[1] and closure.accepted, (icp_m, icp_deg)


def test_bad_inputs_raise_typed_errors(world):
    from findernet.dem import dem_from_points

    canonical, dem = dem_from_points(observe(world, POSE_A, 1), GRID)
    small = DEMConfig(size=100, resolution=0.25)
    _, dem_small = dem_from_points(observe(world, POSE_A, 1), small)
    with pytest.raises(ClosureError, match="differ"):
        close(canonical, canonical, dem, dem_small, config=ClosureConfig(icp=False))
    with pytest.raises(ClosureError, match="empty"):
        register_dems(dem.heights, np.zeros_like(dem.heights), resolution=0.25)
    with pytest.raises(ClosureError, match="resolution"):
        register_dems(dem.heights, dem.heights)
    with pytest.raises(ClosureError, match="square"):
        register_dems(dem.heights[:, :100], dem.heights[:, :100], resolution=0.25)
    with pytest.raises(ClosureError, match="NaN"):
        register_dems(dem.heights, np.full_like(dem.heights, np.nan), resolution=0.25)
    with pytest.raises(InvalidScanError):
        prepare_scan(np.zeros((0, 4), np.float32))

    class Empty:
        points = np.zeros((0, 4), np.float32)
        transform = np.eye(4)

    with pytest.raises(InvalidScanError, match="usable points"):
        prepare_cloud(Empty())
    with pytest.raises(ConfigError):
        ClosureConfig(icp_method="NDT")
    with pytest.raises(ConfigError):
        ClosureConfig.from_dict({"no_such_key": 1})


def _write_sequence(root: Path, world: np.ndarray, poses: list[np.ndarray]) -> Path:
    from findernet.io.kitti import write_kitti_bin
    from findernet.io.sequence import write_poses

    (root / "velodyne").mkdir(parents=True)
    for k, pose in enumerate(poses):
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", observe(world, pose, 100 + k))
    write_poses(root / "poses.txt", np.stack(poses))
    return root


def test_cli_close_and_eval_closure(tmp_path, world, capsys):
    from findernet.cli import main
    from findernet.io.kitti import write_kitti_bin

    pose_b = sensor_pose(0, 0, 180, 2.0, 1.0)
    write_kitti_bin(tmp_path / "a.bin", observe(world, POSE_A, 1))
    write_kitti_bin(tmp_path / "b.bin", observe(world, pose_b, 2))
    assert main(["close", str(tmp_path / "a.bin"), str(tmp_path / "b.bin"), "--out", str(tmp_path / "c")]) == 0
    printed = capsys.readouterr().out
    assert "ACCEPTED" in printed and "yaw" in printed
    report = json.loads((tmp_path / "c" / "report.json").read_text())
    assert {"sequence", "config", "findernet_version", "T", "fitness", "stage"} <= set(report)
    assert pose_error(np.array(report["T"]), relative_pose(POSE_A, pose_b))[0] < ICP_TARGET[0]
    assert (tmp_path / "c" / "registration.png").stat().st_size > 10_000

    # out along x, back in the opposite direction 1.5 m to the side: 3 revisit pairs after a 4-frame exclusion
    poses = [sensor_pose(0, 0, 0, 4.0 * k, 0.0) for k in range(4)]
    poses += [sensor_pose(0, 0, 180, 4.0 * k + 0.5, 1.5) for k in (3, 2, 1)]
    sequence = _write_sequence(tmp_path / "seq", world, poses)
    args = [
        "eval",
        "closure",
        "--sequence",
        str(sequence),
        "--out",
        str(tmp_path / "e"),
        "--exclusion",
        "2",
        "--max-pairs",
        "3",
        "--quiet",
    ]
    assert main(args) == 0
    report = json.loads((tmp_path / "e" / "report.json").read_text())
    assert report["n_pairs"] == 3 and report["by_heading"]["opposite"]["n_pairs"] == 3
    for stage in ("dem", "icp"):
        assert {"success_rate", "rte_m", "rre_deg", "rte_all_m", "rre_all_deg"} <= set(report[stage])
        assert report[stage]["success_rate"] == 1.0
    assert report["icp"]["rte_all_m"] < ICP_TARGET[0] and report["dem"]["rte_all_m"] < DEM_TARGET[0]
    assert (tmp_path / "e" / "closure_errors.png").is_file() and "verification" in report
    assert (
        main(
            [
                "eval",
                "closure",
                "--sequence",
                str(sequence),
                "--out",
                str(tmp_path / "f"),
                "--exclusion",
                "100",
                "--quiet",
            ]
        )
        == 2
    )  # no pair outside the window: a typed error


def test_neighbourhood_max_equals_scipy_maximum_filter():
    from scipy import ndimage

    from findernet.closure.registration import _neighbourhood_max

    values = np.random.default_rng(1).normal(size=(37, 41))
    values[values < 0.3] = -np.inf  # as dem_fitness masks non-structure cells
    np.testing.assert_array_equal(_neighbourhood_max(values), ndimage.maximum_filter(values, size=3))


@pytest.mark.parametrize("limit", [None, 0.2])
def test_band_limited_cross_power_equals_the_whole_spectrum(limit):
    """The phase correlation kept on the block of frequencies below the limit gives the surface and the sub-cell
    peak that the whole masked spectrum gives (an inverse DFT evaluated directly on the upsampled grid)."""
    from findernet.closure import registration

    rng = np.random.default_rng(2)
    a = ndimage_smooth(rng.random((64, 64)))
    b = np.roll(a, (3, -5), axis=(0, 1)) + 0.01 * rng.random((64, 64))
    spectrum_a, spectrum_b = registration._spectrum(a), registration._spectrum(b)
    whole = spectrum_a * np.conj(spectrum_b)
    whole /= np.abs(whole) + 1e-9 * np.abs(whole).max() + 1e-30
    if limit is not None:
        rows, cols = np.fft.fftfreq(64) * 2, np.fft.rfftfreq(64) * 2
        whole *= np.hypot(rows[:, None], cols[None, :]) < limit
    cross = registration._CrossPower(spectrum_a, spectrum_b, limit)
    np.testing.assert_allclose(cross.surface(), np.fft.irfft2(whole, s=(64, 64)), rtol=0, atol=1e-6)  # float32
    peak, top, psr = cross.peak()
    shift, height = cross.refine(peak, 10)
    full = np.fft.irfft2(whole, s=(64, 64))
    assert np.argmax(full) == np.ravel_multi_index(tuple(int(v) % 64 for v in peak), full.shape)
    sidelobes = np.roll(full, (5 - int(peak[0]), 5 - int(peak[1])), axis=(0, 1))  # the peak's 11 x 11 at the corner
    sidelobes[:11, :11] = np.nan
    sidelobes = sidelobes[np.isfinite(sidelobes)]
    assert psr == pytest.approx((top - sidelobes.mean()) / sidelobes.std(), rel=1e-4)
    grid = peak[:, None] + (np.arange(15) - 7) / 10  # the 1/10-cell grid refine samples round the peak
    weights = np.where((np.arange(33) == 0) | (np.arange(33) == 32), 1.0, 2.0)  # Hermitian halves
    kernel_r = np.exp(2j * np.pi * np.outer(grid[0], np.fft.fftfreq(64)))
    kernel_c = np.exp(2j * np.pi * np.outer(np.fft.rfftfreq(64), grid[1])) * weights[:, None]
    local = (kernel_r @ whole @ kernel_c).real / 64**2
    r, c = np.unravel_index(np.argmax(local), local.shape)
    assert height == pytest.approx(local[r, c], abs=1e-6)
    assert np.all(np.abs(shift - (grid[0][r], grid[1][c])) <= 0.05 + 1e-6)  # the parabola moves it < half a step
    assert np.allclose(shift, (-3.0, 5.0), atol=0.5)  # A(p) ~ B(p - d) for B rolled by (3, -5)


def ndimage_smooth(values: np.ndarray) -> np.ndarray:
    from scipy import ndimage

    return ndimage.gaussian_filter(values, 2.0)
