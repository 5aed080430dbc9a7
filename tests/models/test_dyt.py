"""The Differentiable Yaw Transformer recovers known yaws (sign of relative_pose) and is differentiable."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F
from town import box_town, dem_at, sensor_pose, yaw_of

from findernet.models.autoencoder import Autoencoder, ConvTranspose2x2, MaxPool2x2
from findernet.models.dyt import (
    SCREEN_GRIDS,
    YawTransformer,
    cyclic_correlation,
    hann_disc,
    magnitude_spectrum,
    rotate,
)

SIZE, RESOLUTION = 200, 0.25  # the cpu DEM; latents are 4x max-pooled: 50 x 50 at 1 m


def _latents(world, poses) -> torch.Tensor:
    dems = np.stack([dem_at(world, pose, SIZE, RESOLUTION) for pose in poses])
    return F.max_pool2d(torch.from_numpy(dems)[:, None], 4)


def _errors_deg(estimate: torch.Tensor, truth) -> np.ndarray:
    delta = estimate.detach().numpy() - np.asarray(truth)
    return np.degrees(np.abs((delta + np.pi) % (2 * np.pi) - np.pi))


@pytest.fixture(scope="module")
def turned(town):
    """Latent of a sensor at the origin, and of the same sensor turned by every whole degree 0..359."""
    origin = sensor_pose(0.0, 0.0, 0.0)
    poses_b = [sensor_pose(0.0, 0.0, float(y)) for y in range(360)]
    truth = [yaw_of(origin, pose) for pose in poses_b]
    return _latents(town, [origin]).expand(360, -1, -1, -1), _latents(town, poses_b), truth


@pytest.mark.parametrize("variant", ["polar", "spectral", "search"])
def test_recovers_every_whole_degree_within_one_bin(turned, variant):
    latent_a, latents_b, truth = turned
    dyt = YawTransformer(50, variant, n_angles=360, n_radii=24)
    with torch.no_grad():
        yaw, rotated, probabilities = dyt(latent_a, latents_b)
    errors = _errors_deg(yaw, truth)
    # One 1-degree bin; the spectral variant sees the 1 m cells' aliasing a little more (mean 0.4 deg).
    tolerance = 1.0 if variant == "polar" else 1.5
    assert errors.max() < tolerance, f"worst {errors.max():.2f} deg at {errors.argmax()} deg"
    assert errors.mean() < 0.5
    assert np.allclose(probabilities.sum(-1).numpy(), 1.0, atol=1e-4)


@pytest.mark.parametrize("variant", ["spectral", "search"])
def test_sign_follows_relative_pose_with_translation(town, variant):
    """B is 2.5 m away and turned: the translation-invariant variants still return the yaw of T_ab."""
    pose_a = sensor_pose(1.0, 2.0, 20.0)
    poses_b = [sensor_pose(3.0, 0.5, 20.0 + d) for d in (-135.0, -90.0, -30.0, 45.0, 90.0, 180.0)]
    truth = [yaw_of(pose_a, pose) for pose in poses_b]
    dyt = YawTransformer(50, variant, n_angles=360, n_radii=24)
    with torch.no_grad():
        yaw, _, _ = dyt(_latents(town, [pose_a] * len(poses_b)), _latents(town, poses_b))
    assert _errors_deg(yaw, truth).max() < 1.5


def _blind(dem: np.ndarray) -> np.ndarray:
    """The DEM without the sensor-frame sectors a Segway-mounted scanner like NCLT's does not see."""
    centres = (np.arange(SIZE) + 0.5) * RESOLUTION - SIZE * RESOLUTION / 2
    azimuth = np.degrees(np.arctan2(centres[None, :], centres[:, None]))  # row ~ x, column ~ y
    return np.where((np.abs(azimuth) > 140) | ((azimuth > 75) & (azimuth < 100)), 0.0, dem).astype(np.float32)


def test_search_keeps_the_yaw_where_blind_sectors_mislead_the_spectrum(town):
    """Views 1-4 m apart at random yaws, each missing the sectors behind it: the spectra of the two partial views
    correlate best at wrong yaws (8 of 24 > 5 deg when written), the translation search does not."""
    rng = np.random.default_rng(0)
    pose_a = sensor_pose(1.0, 2.0, 20.0)
    poses_b = [sensor_pose(1 + rng.uniform(-3, 3), 2 + rng.uniform(-3, 3), 20 + d) for d in rng.uniform(-180, 180, 24)]
    truth = [yaw_of(pose_a, pose) for pose in poses_b]
    views = [
        torch.from_numpy(np.stack([_blind(dem_at(town, p, SIZE, RESOLUTION)) for p in poses]))
        for poses in ([pose_a] * len(poses_b), poses_b)
    ]
    latent_a, latent_b = (F.max_pool2d(view[:, None], 4) for view in views)
    errors = {}
    for variant in ("spectral", "search"):
        with torch.no_grad():
            errors[variant] = _errors_deg(
                YawTransformer(50, variant, n_angles=360, n_radii=24)(latent_a, latent_b)[0], truth
            )
    assert (errors["spectral"] > 5).sum() >= 6
    assert (errors["search"] > 5).sum() <= 1 and np.median(errors["search"]) < 1.0


def test_rotated_latent_matches_b(town):
    origin = sensor_pose(0.0, 0.0, 0.0)
    pose_b = sensor_pose(0.0, 0.0, 90.0)
    latent_a, latent_b = _latents(town, [origin]), _latents(town, [pose_b])
    dyt = YawTransformer(50, "polar", n_angles=360, n_radii=24)
    with torch.no_grad():
        _, rotated, _ = dyt(latent_a, latent_b)
    disc = torch.from_numpy(np.hypot(*np.meshgrid(np.arange(50) - 24.5, np.arange(50) - 24.5)) < 22)
    before = (latent_a - latent_b).abs()[..., disc].mean()
    after = (rotated - latent_b).abs()[..., disc].mean()
    assert after < 0.25 * before


def test_rotate_is_a_quarter_turn_permutation():
    image = torch.arange(16.0).reshape(1, 1, 4, 4)
    # out(p) = in(Rz(90) p): out(x, y) = in(-y, x); with row ~ x, col ~ y: out[r, c] = in[3 - c, r]
    expected = image[0, 0].flip(0).T
    assert torch.allclose(rotate(image, torch.tensor([math.pi / 2]))[0, 0], expected, atol=1e-5)


def test_a_half_turn_is_the_grid_reversed():
    """DYT takes its flipped yaw candidates by reversing the rotated latents, not by resampling them again."""
    latents, yaw = torch.randn(5, 4, 50, 50), torch.tensor([-3.0, -1.2, 0.0, 0.4, 2.9])
    turned = rotate(latents, torch.remainder(yaw, 2 * math.pi) - math.pi)
    assert torch.allclose(turned, rotate(latents, yaw).flip(-2, -1), atol=1e-4)


def test_inference_fast_paths_equal_the_autograd_ones():
    """The fast paths taken without autograd (numpy's magnitude of the half-plane FFT, strided max-pooling, the
    transposed convolution as a pixel shuffle, the whole decoder as sub-pixel convolutions) give the autograd paths'
    numbers; the spectrum is the shifted |FFT2| of the zero-padded windowed latent."""
    latents, window = torch.rand(3, 4, 50, 50), hann_disc(50)
    reference = torch.fft.fftshift(torch.fft.fft2(latents * window, s=(100, 100)).abs(), dim=(-2, -1))
    with torch.no_grad():
        fast = magnitude_spectrum(latents, window, log=True)
    slow = magnitude_spectrum(latents.requires_grad_(), window, log=True)
    assert torch.allclose(fast, slow, atol=1e-4) and torch.allclose(fast, torch.log1p(reference), atol=1e-4)
    for shape in ((2, 16, 200, 200), (1, 4, 51, 49)):  # odd sides drop their last row / column
        images = torch.randn(shape)
        with torch.no_grad():
            assert torch.equal(MaxPool2x2()(images), F.max_pool2d(images, 2))
    for channels in ((4, 16), (16, 1)):  # the decoder's two layers
        layer, images = ConvTranspose2x2(*channels), torch.randn(3, channels[0], 25, 31)
        with torch.no_grad():
            assert torch.allclose(
                layer(images), F.conv_transpose2d(images, layer.weight, layer.bias, stride=2), atol=1e-5
            )
    for hidden, latent in ((16, 4), (8, 6)):  # the whole decoder as sub-pixel convolutions and one rearrangement
        autoencoder, latents = Autoencoder(hidden, latent), torch.randn(2, latent, 25, 31)
        with torch.no_grad():
            slow = F.conv_transpose2d(autoencoder.decoder[:2](latents), autoencoder.decoder[2].weight, stride=2)
            slow += autoencoder.decoder[2].bias
        fast = autoencoder.decode_array(latents)
        assert fast.shape == (2, 100, 124) and np.allclose(fast, slow[:, 0].numpy(), atol=1e-5)


def test_fft_correlation_equals_concatenated_sliding_product():
    a, b = torch.randn(2, 6, 36), torch.randn(2, 6, 36)
    a_cat = torch.cat([a, a], dim=-1)
    slid = torch.stack([(a_cat[:, :, s : s + 36] * b).sum((1, 2)) for s in range(36)], dim=-1)
    assert torch.allclose(cyclic_correlation(a, b), slid, atol=1e-4)


@pytest.mark.parametrize("variant", ["polar", "spectral", "search"])
def test_gradient_flows_through_yaw_and_rotation(town, variant):
    latent_a = _latents(town, [sensor_pose(0.0, 0.0, 0.0)]).requires_grad_(True)
    latent_b = _latents(town, [sensor_pose(0.5, 0.0, 33.3)])
    dyt = YawTransformer(50, variant, n_angles=360, n_radii=24)
    yaw, rotated, _ = dyt(latent_a, latent_b)
    (yaw.sum() + rotated.sum()).backward()
    assert latent_a.grad is not None and latent_a.grad.abs().sum() > 0
    latent_a.grad = None
    yaw, _, _ = dyt(latent_a, latent_b)
    yaw.sum().backward()
    assert latent_a.grad.abs().sum() > 0


@pytest.mark.parametrize("variant", ["polar", "spectral", "search"])
def test_one_latent_against_many_equals_the_paired_form(turned, variant):
    latent_a, latents_b, _ = turned
    dyt = YawTransformer(50, variant, n_angles=360, n_radii=24)
    with torch.no_grad():
        yaw_one, rotated_one, _ = dyt(latent_a[:1], latents_b[::30])
        yaw_pairs, rotated_pairs, _ = dyt(latent_a[:12], latents_b[::30])
    assert torch.allclose(yaw_one, yaw_pairs, atol=1e-6)
    assert torch.allclose(rotated_one, rotated_pairs, atol=1e-6)
    if variant == "search":  # its candidates taken SEARCH_BATCH at a time: each as if searched alone
        with torch.no_grad():
            together = dyt.search_peaks(latent_a[:1], latents_b[::30])
            alone = [dyt.search_peaks(latent_a[:1], b[None]) for b in latents_b[::30]]
        for values, singles in zip(together, zip(*alone, strict=True), strict=True):
            assert torch.allclose(values, torch.cat(singles), atol=1e-6)


@pytest.mark.parametrize("grid", list(SCREEN_GRIDS))
def test_the_screen_puts_the_same_place_above_other_places(town, grid):
    """The coarse stage alone (``YawTransformer.coarse_peaks``, its best turn) scores views of the query's place up
    to 4 m away at any yaw, each missing the sectors behind it, above views of two other towns: on the "search" grid
    7 of 8 above them all (when written); the "fast" grid's 3 m cells blur these small boxes and it separates less,
    the same place higher on average (by 0.57, when written), hence kept for deep screens (60 of 300). Candidates taken
    SEARCH_BATCH at a time score as each alone, and the search given the "search" grid's peaks returns what it
    returns computing them itself."""
    rng = np.random.default_rng(1)
    pose_a = sensor_pose(1.0, 2.0, 20.0)
    same = [sensor_pose(1 + rng.uniform(-3, 3), 2 + rng.uniform(-3, 3), d) for d in rng.uniform(-180, 180, 8)]
    other = [sensor_pose(*rng.uniform(-20, 20, 2), rng.uniform(-180, 180)) for _ in range(8)]
    views = [_blind(dem_at(town, pose, SIZE, RESOLUTION)) for pose in [pose_a, *same]]
    views += [_blind(dem_at(box_town(seed), pose, SIZE, RESOLUTION)) for seed in (1, 2) for pose in other]
    latents = F.max_pool2d(torch.from_numpy(np.stack(views))[:, None], 4)
    dyt = YawTransformer(50, "search", n_angles=360, n_radii=24)
    with torch.no_grad():
        coarse = dyt.coarse_peaks(latents[:1], latents[1:], grid)
        alone = torch.cat([dyt.coarse_peaks(latents[:1], b[None], grid) for b in latents[1:]], dim=1)
    alike = coarse.amax(dim=0)
    assert coarse.shape == (round(360 / SCREEN_GRIDS[grid][0]), len(views) - 1)
    if grid == "search":
        assert (alike[: len(same)] > alike[len(same) :].max()).sum() >= 7
    else:
        assert alike[: len(same)].mean() > alike[len(same) :].mean() + 0.3
    assert torch.allclose(coarse, alone, atol=1e-6)
    if grid == "search":
        with torch.no_grad():
            given = dyt.search_peaks(latents[:1], latents[1:], coarse)
            searched = dyt.search_peaks(latents[:1], latents[1:])
        assert all(torch.equal(a, b) for a, b in zip(given, searched, strict=True))  # not recomputed
    with pytest.raises(ValueError, match="screen grid"):
        dyt.coarse_peaks(latents[:1], latents[1:], "finest")
