"""Scan Context and M2DP, written from their papers: invariances and the FFT shift search."""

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


def test_scan_context_shape_and_bins():
    points = np.array([[1.0, 0.0, 0.5, 0], [1.0, 0.01, 1.5, 0], [-50.0, 0.0, 3.0, 0], [90.0, 0.0, 9.0, 0]], np.float32)
    desc = sc.scan_context(points)
    assert desc.matrix.shape == (20, 60) and desc.ring_key.shape == (20,)
    # (1, 0): ring 0, angle 0 -> sector 30; max height 1.5 + 2.0 offset
    assert desc.matrix[0, 30] == pytest.approx(3.5)
    # (-50, 0): ring floor(50 / 4) = 12, angle pi -> last sector
    assert desc.matrix[12, 59] == pytest.approx(5.0)
    assert np.count_nonzero(desc.matrix) == 2  # the point at 90 m is beyond 80 m
    assert desc.ring_key[0] == pytest.approx(1 / 60)


@pytest.mark.parametrize("yaw_deg, shift", [(36.0, 6), (-90.0, 45), (180.0, 30)])
def test_scan_context_recovers_a_yawed_copy(yaw_deg, shift):
    cloud = structured_cloud()
    a, b = sc.scan_context(cloud), sc.scan_context(yawed(cloud, yaw_deg))
    distance, found = sc.distance(a, b)
    assert distance < 1e-6
    assert found == shift
    np.testing.assert_allclose(a.ring_key, b.ring_key)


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
    np.testing.assert_allclose(sc.distance_matrix(mats, mats, max_bytes=1), fast.min(-1))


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
