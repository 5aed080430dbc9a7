"""Scan Context and M2DP as their authors' released code does them: bins, keys, shift search, invariances."""

import numpy as np
import pytest

from findernet.errors import InvalidScanError
from findernet.eval import m2dp as m2dp_lib
from findernet.eval import scancontext as sc
from findernet.geometry import rpy_matrix


def structured_cloud(seed: int = 0) -> np.ndarray:
    """Ground plus a few asymmetric blocks around the sensor, N x 4."""
    rng = np.random.default_rng(seed)
    ground = np.column_stack([rng.uniform(-40, 40, (6000, 2)), np.full(6000, -1.7)])
    blocks = []
    for _ in range(8):
        centre = rng.uniform(-35, 35, 2)
        block = rng.uniform(-1, 1, (500, 3)) * [rng.uniform(1, 4), rng.uniform(1, 4), 1.0]
        block[:, 2] = rng.uniform(-1.7, rng.uniform(0, 6), 500)
        blocks.append(block + [*centre, 0.0])
    xyz = np.concatenate([ground, *blocks])
    return np.column_stack([xyz, np.zeros(len(xyz))]).astype(np.float32)


def yawed(points, yaw_deg):
    out = points.copy()
    out[:, :3] = points[:, :3] @ rpy_matrix(0.0, 0.0, np.radians(yaw_deg)).T.astype(np.float32)
    return out


def test_scan_context_bins_follow_the_released_code():
    # ring = ceil(r / 4 m) - 1, sector = ceil(azimuth / 6 deg) - 1 (azimuth in [0, 360) from +x), both >= 0
    points = np.array(
        [
            [1.0, 0.0, 0.5, 0],
            [1.0, 0.01, 1.5, 0],
            [-50.0, 0.0, 3.0, 0],
            [0.0, 8.0, -4.0, 0],
            [80.0, 0.0, 1.0, 0],
            [90.0, 0.0, 9.0, 0],
        ],
        np.float32,
    )
    desc = sc.scan_context(points)
    assert desc.matrix.shape == (20, 60) and desc.ring_key.shape == (20,) and sc.sector_key(desc.matrix).shape == (60,)
    assert desc.matrix[0, 0] == pytest.approx(3.5)  # (1, 0) and (1, 0.01): max height 1.5 + LIDAR_HEIGHT 2.0
    assert desc.matrix[12, 29] == pytest.approx(5.0)  # r = 50 -> ceil(12.5) = 13; azimuth 180 -> ceil(30) = 30
    assert desc.matrix[1, 14] == pytest.approx(-2.0)  # r = 8 -> ceil(2) = 2 (an edge goes down); a negative max stays
    assert desc.matrix[19, 0] == pytest.approx(3.0)  # r = 80 is kept (the code skips only r > 80)
    assert np.count_nonzero(desc.matrix) == 4  # the point at 90 m is dropped
    assert desc.ring_key[0] == pytest.approx(3.5 / 60)  # row mean, empty bins count as 0


def test_ring_key_is_the_row_mean_and_the_paper_key_the_occupancy():
    cloud = structured_cloud()
    cloud[:50, 2] = -5.0  # some bins with a negative maximum
    desc = sc.scan_context(cloud)
    np.testing.assert_allclose(desc.ring_key, desc.matrix.mean(axis=1), rtol=1e-6)
    np.testing.assert_allclose(sc.sector_key(desc.matrix), desc.matrix.mean(axis=0), rtol=1e-6)
    paper = sc.scan_context(cloud, PAPER)
    np.testing.assert_array_equal(paper.matrix, desc.matrix)
    np.testing.assert_allclose(paper.ring_key, (desc.matrix != 0).mean(axis=1), rtol=1e-6)
    assert not np.allclose(paper.ring_key, desc.ring_key)


PAPER = sc.ScanContextConfig(ring_key="occupancy", search_ratio=None)


@pytest.mark.parametrize("config", [sc.ScanContextConfig(), PAPER], ids=["released-code", "paper"])
@pytest.mark.parametrize("yaw_deg, shift", [(36.0, 6), (-90.0, 45), (180.0, 30)])
def test_scan_context_recovers_a_yawed_copy(yaw_deg, shift, config):
    cloud = structured_cloud()
    a, b = sc.scan_context(cloud, config), sc.scan_context(yawed(cloud, yaw_deg), config)
    distance, found = sc.distance(a, b, config)
    assert distance < 1e-6
    assert found == shift
    np.testing.assert_allclose(a.ring_key, b.ring_key, rtol=1e-6)


@pytest.mark.parametrize("k", [5, 17, 30, 52])
def test_sector_key_shift_and_window_find_a_rotation_by_k_sectors(k):
    cloud = structured_cloud(seed=3)
    config = sc.ScanContextConfig()
    assert config.search_radius == 3  # round(0.5 x SEARCH_RATIO 0.1 x 60 sectors)
    a, b = sc.scan_context(cloud, config), sc.scan_context(yawed(cloud, 6.0 * k), config)
    assert sc.sector_key_shifts(sc.sector_key(a.matrix[None]), sc.sector_key(b.matrix[None]))[0, 0] == k
    distance, found = sc.distance(a, b, config)
    assert found == k and distance < 1e-3


def released_code_distance(sc1: np.ndarray, sc2: np.ndarray, radius: int) -> float:
    """The released C++ distanceBtnScanContext, written as loops: sector-key argmin over right circular
    shifts of sc2, then the column cosine (empty columns skipped) within +- radius shifts."""
    sectors = sc1.shape[1]
    key1, key2 = sc1.mean(axis=0), sc2.mean(axis=0)
    init = min(range(sectors), key=lambda s: np.linalg.norm(key1 - np.roll(key2, s)))
    best = np.inf
    for s in {(init + i) % sectors for i in range(-radius, radius + 1)}:
        shifted = np.roll(sc2, s, axis=1)
        sims = [
            a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
            for a, b in zip(sc1.T, shifted.T, strict=True)
            if np.any(a) and np.any(b)
        ]
        best = min(best, 1.0 - np.mean(sims))
    return best


def test_windowed_distance_matches_the_released_procedure():
    rng = np.random.default_rng(4)
    mats = rng.uniform(-1, 3, (4, 20, 60)) * (rng.random((4, 1, 60)) > 0.3)  # some empty columns
    mats[:, :, :15] *= 3.0  # a sector-key profile, so the initial shift is meaningful
    fast = sc.distance_matrix(mats, mats, sc.ScanContextConfig())
    for q in range(4):
        for d in range(4):
            assert fast[q, d] == pytest.approx(released_code_distance(mats[q], mats[d], 3), abs=1e-9)
    exhaustive = sc.distance_matrix(mats, mats, PAPER)
    assert np.all(fast >= exhaustive - 1e-12) and np.any(fast > exhaustive + 1e-3)  # the window does restrict
    np.testing.assert_allclose(exhaustive, sc.shift_distances(mats, mats).min(-1))


def test_empty_columns_are_skipped_not_counted():
    rng = np.random.default_rng(2)
    full = rng.uniform(0.5, 3.0, (20, 60))
    partial = full.copy()
    partial[:, 10:30] = 0.0  # 20 empty columns in one matrix only
    a = sc.ScanContext(full.astype(np.float32), full.mean(1))
    b = sc.ScanContext(partial.astype(np.float32), partial.mean(1))
    distance, shift = sc.distance(a, b, PAPER)
    assert shift == 0 and distance == pytest.approx(0.0, abs=1e-6)  # averaging over all 60 would give 1/3
    assert sc.shift_distances(full[None], partial[None])[0, 0, 0] == pytest.approx(0.0, abs=1e-9)
    negative = partial.copy()
    negative[:, 10] = -1.0  # a column of negative heights is not empty
    cos = full[:, 10] @ negative[:, 10] / (np.linalg.norm(full[:, 10]) * np.linalg.norm(negative[:, 10]))
    assert sc.shift_distances(full[None], negative[None])[0, 0, 0] == pytest.approx((1 - cos) / 41)
    assert sc.shift_distances(full[None], np.zeros((1, 20, 60)))[0, 0, 0] == 1.0  # nothing in common


def test_scan_context_variants_are_registered_and_say_which_they_are():
    from findernet.eval.methods import METHODS, MethodOptions, build_methods

    assert {"scancontext", "scancontext-paper", "scancontext-levelled"} <= set(METHODS)
    released, paper, levelled = build_methods(
        "scancontext,scancontext-paper,scancontext-levelled", MethodOptions(candidates=7)
    )
    assert (released.config.ring_key, released.config.search_radius, released.config.height_offset) == ("mean", 3, 2.0)
    assert (paper.config.ring_key, paper.config.search_radius, paper.config.height_offset) == ("occupancy", None, 2.0)
    assert (levelled.config.ring_key, levelled.config.search_radius, levelled.config.height_offset) == ("mean", 3, 0.0)
    assert released.config.candidates == paper.config.candidates == levelled.config.candidates == 7
    for method in (released, levelled):
        summary = method.summary()
        assert summary["ring_key"] == "row mean height (authors' released code)"
        assert summary["variant"].startswith("authors' released code")
        assert "+-3 of 60 columns" in summary["shift_search"]
    assert paper.summary()["ring_key"] == "share of occupied bins per ring (paper)"
    assert paper.summary()["shift_search"] == "every column shift (paper)"
    assert paper.summary()["variant"].startswith("paper")
    assert levelled.summary()["levelling"] == "findernet.canonical.canonicalize"


def test_scan_context_docstring_states_the_defaults():
    c = sc.ScanContextConfig()
    doc = " ".join(sc.__doc__.split())
    assert f"{c.rings} rings x {c.sectors} sectors up to {c.max_range:g} m" in doc
    assert f"z + {c.height_offset:.1f} m (LIDAR_HEIGHT" in doc
    assert "ring key (``makeRingkeyFromScancontext``): the mean of each row" in doc
    assert f"SEARCH_RATIO = {c.search_ratio}, i.e. +- {c.search_radius} of {c.sectors} columns" in doc
    assert f"NUM_CANDIDATES_FROM_TREE = {c.candidates}" in doc
    assert "skips the others" in doc
    assert '``ring_key="occupancy"`` with ``search_ratio=None`` is the paper\'s variant' in doc


def test_scan_context_off_grid_yaw_still_close_and_other_places_far():
    cloud = structured_cloud()
    a = sc.scan_context(cloud)
    near, shift = sc.distance(a, sc.scan_context(yawed(cloud, 40.0)))
    far, _ = sc.distance(a, sc.scan_context(structured_cloud(seed=5)))
    assert shift in (6, 7) and near < 0.5 * far


def test_fft_shift_distances_match_the_direct_formula():
    rng = np.random.default_rng(1)
    mats = rng.uniform(0, 3, (3, 20, 60)) * (rng.random((3, 1, 60)) > 0.3)  # some empty columns
    fast = sc.shift_distances(mats, mats)
    for q in range(3):
        for d in range(3):
            for n in (0, 7, 59):
                a, b = mats[q], np.roll(mats[d], -n, axis=1)  # column j of b = column j + n of mats[d]
                na, nb = np.linalg.norm(a, axis=0), np.linalg.norm(b, axis=0)
                both = (na > 0) & (nb > 0)
                cos = (a * b).sum(0)[both] / (na[both] * nb[both])
                assert fast[q, d, n] == pytest.approx(1 - cos.mean())
    np.testing.assert_allclose(sc.distance_matrix(mats, mats, PAPER, max_bytes=1), fast.min(-1))


def test_ring_key_candidates_respect_the_mask():
    keys = np.array([[0.0], [0.1], [0.2], [5.0], [0.05]])
    allowed = np.array([False, True, True, True, False])
    assert sorted(sc.ring_key_candidates(keys, 0, allowed, 2)) == [1, 2]
    assert sorted(sc.ring_key_candidates(keys, 0, allowed, 10)) == [1, 2, 3]


def test_scan_context_rejects_empty_clouds():
    with pytest.raises(InvalidScanError, match="80"):
        sc.scan_context(np.array([[100.0, 0, 0, 0]], np.float32))


def test_m2dp_is_rotation_and_translation_invariant():
    cloud = structured_cloud()
    moved = cloud.copy()
    moved[:, :3] = cloud[:, :3] @ rpy_matrix(0.3, -0.2, 1.1).T.astype(np.float32) + [5.0, -3.0, 1.0]
    a, b = m2dp_lib.m2dp(cloud), m2dp_lib.m2dp(moved)
    other = m2dp_lib.m2dp(structured_cloud(seed=5))
    assert a.shape == (192,)
    assert np.linalg.norm(a - b) < 1e-3
    assert np.linalg.norm(a - other) > 0.05


def test_m2dp_signature_rows_are_distributions():
    signature = m2dp_lib.signature_matrix(structured_cloud())
    assert signature.shape == (64, 128)
    np.testing.assert_allclose(signature.sum(axis=1), 1.0)
    with pytest.raises(InvalidScanError):
        m2dp_lib.m2dp(np.zeros((2, 4), np.float32))


def test_m2dp_projection_axes_are_the_released_codes():
    config = m2dp_lib.M2DPConfig()
    x_axis, y_axis = m2dp_lib.projection_planes(config)
    az, el = (
        a.ravel()
        for a in np.meshgrid(np.linspace(-np.pi / 2, np.pi / 2, 4), np.linspace(0, np.pi / 2, 16), indexing="ij")
    )
    normals = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    np.testing.assert_allclose(x_axis, np.array([[1.0], [0.0], [0.0]]) - normals[0] * normals, atol=1e-12)
    length = np.sqrt(1 - normals[0] ** 2)  # not unit-normalized, as in M2DP.m
    np.testing.assert_allclose(np.linalg.norm(x_axis, axis=0), length, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(y_axis, axis=0), length, atol=1e-12)
    for a, b in ((x_axis, normals), (y_axis, normals), (x_axis, y_axis)):
        np.testing.assert_allclose(np.sum(a * b, axis=0), 0.0, atol=1e-12)
    assert np.isclose(length.min(), 0.5)  # azimuth +-30 deg, elevation 0: the projection shrinks by half


def reference_signature(cloud: np.ndarray, config: m2dp_lib.M2DPConfig) -> np.ndarray:
    """M2DP.m's GetSignatureMatrix with CountVote2D's bin rule, as loops over planes (float64)."""
    max_rho = np.sqrt(np.max(np.sum(cloud**2, axis=1)))
    theta_edges = np.linspace(-np.pi, np.pi, config.sectors + 1)
    rho_edges = np.linspace(0, np.sqrt(max_rho), config.rings + 1) ** 2
    rows = []
    for azimuth in np.linspace(-np.pi / 2, np.pi / 2, config.azimuths):
        for elevation in np.linspace(0, np.pi / 2, config.elevations):
            normal = np.array(
                [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
            )
            px = np.array([1.0, 0.0, 0.0]) - normal[0] * normal
            py = np.cross(normal, px)
            u, v = cloud @ px, cloud @ py
            theta, rho = np.arctan2(v, u), np.hypot(u, v)
            # CountVote2D: the first bin whose upper edge exceeds the value, else the last
            t = np.minimum(np.searchsorted(theta_edges[1:], theta, side="right"), config.sectors - 1)
            r = np.minimum(np.searchsorted(rho_edges[1:], rho, side="right"), config.rings - 1)
            rows.append(np.bincount(r * config.sectors + t, minlength=config.rings * config.sectors) / len(cloud))
    return np.array(rows)


def test_m2dp_signature_matches_the_released_binning():
    config = m2dp_lib.M2DPConfig()
    cloud = structured_cloud()
    fast = m2dp_lib.signature_matrix(cloud, config)
    reference = reference_signature(m2dp_lib.principal_frame(cloud[:, :3].astype(np.float64)), config)
    assert fast.shape == reference.shape == (64, 128)
    # float32 binning may move a handful of points that sit on an edge
    assert np.abs(fast - reference).sum(axis=1).max() * len(cloud) <= 4


def test_m2dp_axis_signs_matlab_convention_and_its_yaw_dependence():
    cloud = structured_cloud()
    xyz = cloud[:, :3].astype(np.float64)
    centred = xyz - xyz.mean(axis=0)
    frame = m2dp_lib.principal_frame(xyz, "matlab")
    axes = np.linalg.lstsq(centred, frame, rcond=None)[0]  # columns: the principal axes used
    assert np.all(axes[np.argmax(np.abs(axes), axis=0), np.arange(3)] > 0)  # MATLAB pca's sign rule
    turned = yawed(cloud, 180.0)
    skew = m2dp_lib.M2DPConfig()
    matlab = m2dp_lib.M2DPConfig(axis_signs="matlab")
    assert np.linalg.norm(m2dp_lib.m2dp(cloud, skew) - m2dp_lib.m2dp(turned, skew)) < 1e-3
    assert np.linalg.norm(m2dp_lib.m2dp(cloud, matlab) - m2dp_lib.m2dp(turned, matlab)) > 0.05


def test_m2dp_docstring_states_the_defaults():
    c = m2dp_lib.M2DPConfig()
    doc = " ".join(m2dp_lib.__doc__.split())
    assert f"p = {c.azimuths} azimuths" in doc and f"q = {c.elevations} elevations" in doc
    assert f"l = {c.rings} rings" in doc and f"t = {c.sectors} sectors" in doc
    assert f"a {c.length}-value descriptor" in doc and c.length == 192
    assert "not unit-normalized" in doc and f'``axis_signs="{c.axis_signs}"``' in doc
