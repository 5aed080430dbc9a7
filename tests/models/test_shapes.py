"""Layer output shapes against seed Tables 4 and 5, for the paper and cpu configurations."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from findernet.errors import ConfigError, ShapeMismatchError
from findernet.models import FinderNet, ModelConfig
from findernet.models.finder import PEAK_WEIGHT


@pytest.fixture(scope="module")
def paper():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.paper()).eval()


@pytest.fixture(scope="module")
def cpu():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.cpu()).eval()


def _layer_shapes(sequential: torch.nn.Sequential, x: torch.Tensor) -> list[tuple]:
    shapes = []
    for layer in sequential:
        x = layer(x)
        if not isinstance(layer, torch.nn.ReLU):
            shapes.append(tuple(x.shape[1:]))
    return shapes


def test_paper_autoencoder_matches_table_4(paper):
    dem = torch.rand(1, 1, 500, 500)
    with torch.no_grad():
        encoder = _layer_shapes(paper.autoencoder.encoder, dem)
        latent = paper.encode(dem)
        decoder = _layer_shapes(paper.autoencoder.decoder, latent)
    assert encoder == [(16, 500, 500), (16, 250, 250), (4, 250, 250), (4, 125, 125)]
    assert decoder == [(16, 250, 250), (1, 500, 500)]
    assert tuple(paper.decode(latent).shape) == (1, 1, 500, 500)


def test_paper_difference_cnn_matches_table_5(paper):
    latent = torch.rand(1, 4, 125, 125)
    with torch.no_grad():
        features = paper.features(latent)
        assert tuple(features.shape) == (1, 10, 32, 32)
        volume = paper.difference(features, paper.features(torch.rand(1, 4, 125, 125)))
        assert tuple(volume.shape) == (1, 10, 1024, 1024)
        convs = _layer_shapes(paper.distance_cnn.convs, volume)
        assert convs == [(64, 510, 510), (32, 253, 253), (4, 127, 127)]
        linear = [layer.out_features for layer in paper.distance_cnn.mlp if isinstance(layer, torch.nn.Linear)]
        assert paper.distance_cnn.mlp[0].in_features == 64516
        assert linear == [100, 10, 1]
        distance = paper.distance_cnn(volume)
    assert tuple(distance.shape) == (1,) and float(distance) >= 0


def test_difference_layer_is_elementwise_abs_difference(cpu):
    a, b = torch.rand(2, 10, 8, 8), torch.rand(2, 10, 8, 8)
    volume = cpu.difference(a, b)
    assert tuple(volume.shape) == (2, 10, 64, 64)
    assert torch.isclose(volume[1, 3, 5, 17], (a[1, 3].flatten()[5] - b[1, 3].flatten()[17]).abs())


def test_cpu_config_full_pipeline_shapes(cpu):
    config = cpu.config
    assert (config.dem.size, config.dem.resolution, config.latent_size) == (200, 0.25, 50)
    dems = torch.rand(3, 1, 200, 200)
    with torch.no_grad():
        latents = cpu.encode(dems)
        assert tuple(latents.shape) == (3, 4, 50, 50)
        assert tuple(cpu.decode(latents).shape) == (3, 1, 200, 200)
        yaw, rotated = cpu.align(latents, latents.flip(0))
        assert tuple(yaw.shape) == (3,) and tuple(rotated.shape) == (3, 4, 50, 50)
        distance = cpu.distance(latents, latents.flip(0))
        descriptor = cpu.global_descriptor(latents)
    assert tuple(distance.shape) == (3,) and (distance >= 0).all()
    assert torch.allclose(descriptor.norm(dim=1), torch.ones(3))


def test_wrong_dem_size_is_rejected(cpu):
    with pytest.raises(ShapeMismatchError, match="200 x 200"):
        cpu.encode(torch.rand(1, 1, 500, 500))
    with pytest.raises(ShapeMismatchError, match="latent"):
        cpu.distance(torch.rand(1, 4, 125, 125), torch.rand(1, 4, 125, 125))


def test_config_round_trips_through_dict():
    for config in (ModelConfig.cpu(), ModelConfig.paper(), ModelConfig.cpu(dyt="polar")):
        assert ModelConfig.from_dict(config.to_dict()) == config


def test_encode_dems_takes_dem_objects_and_arrays(cpu):
    from findernet.dem import DEM
    from findernet.models import encode_dems

    heights = np.random.default_rng(0).uniform(0, 3, (3, 200, 200)).astype(np.float32)
    latents = encode_dems(cpu, [DEM(heights[0], 0.25), heights[1], heights[2]], batch_size=2)
    assert latents.shape == (3, 4, 50, 50) and latents.dtype == np.float32
    with torch.no_grad():
        assert np.allclose(latents[1], cpu.encode(torch.from_numpy(heights[1:2])[:, None])[0].numpy(), atol=1e-5)
    with pytest.raises(ShapeMismatchError):
        encode_dems(cpu, [np.zeros((500, 500), np.float32)])


def test_align_takes_one_query_or_as_many_as_candidates(cpu):
    latents = torch.rand(3, 4, 50, 50)
    with torch.no_grad():
        yaw, rotated = cpu.align(latents[:1], latents)
    assert tuple(yaw.shape) == (3,) and tuple(rotated.shape) == (3, 4, 50, 50)
    with pytest.raises(ShapeMismatchError, match="one latent_a or as many"):
        cpu.align(latents[:2], latents)
    with torch.no_grad():
        scored_yaw, peak = cpu.align_scored(latents[:1], latents)
    assert torch.equal(scored_yaw, yaw) and tuple(peak.shape) == (3,)
    with pytest.raises(ShapeMismatchError, match="one latent_a or as many"):
        cpu.align_scored(latents[:2], latents)
    with torch.no_grad():
        assert torch.equal(cpu.rank_pairs(latents[:1], latents, "dyt")[1], -peak)
        assert torch.allclose(cpu.rank_pairs(latents[:1], latents)[1], cpu.distance(latents[:1], latents))
        combined = cpu.rank_pairs(latents[:1], latents, "combined")
        assert torch.equal(combined[0], yaw)
        assert torch.allclose(combined[1], cpu.distance(latents[:1], latents) - PEAK_WEIGHT * peak, atol=1e-5)
    with pytest.raises(ConfigError, match="rank_pairs"):
        cpu.rank_pairs(latents[:1], latents, "nearest")
    spectral = FinderNet(replace(cpu.config, dyt="spectral"))
    with pytest.raises(ConfigError, match="search DYT"):
        spectral.align_scored(latents[:1], latents)
    with pytest.raises(ConfigError, match="search DYT"):
        spectral.rank_pairs(latents[:1], latents, "combined")


class _ShiftingAutoencoder(torch.nn.Module):
    """Encodes to the DEM itself and decodes it displaced by a known offset (cells): a biased decoder."""

    def __init__(self, offset):
        super().__init__()
        self.offset = offset
        self.anchor = torch.nn.Parameter(torch.zeros(1))  # gives the module a device

    @property
    def device(self):
        return self.anchor.device

    def encode(self, dems):
        return dems

    def decode(self, latents):
        from scipy.ndimage import shift as displace

        return torch.from_numpy(np.stack([displace(x[0].numpy(), self.offset, order=1)[None] for x in latents]))

    def decode_array(self, latents):
        return self.decode(latents)[:, 0].numpy()


def test_measure_decoder_offset_finds_a_known_displacement():
    from findernet.train import measure_decoder_offset

    rng = np.random.default_rng(2)
    dems = []
    for _ in range(5):
        heights = np.zeros((200, 200), np.float32)
        for _ in range(80):
            r, c = rng.integers(10, 190, 2)
            heights[r : r + rng.integers(3, 10), c : c + rng.integers(3, 10)] = rng.uniform(0.5, 5)
        dems.append(heights)
    row, col = measure_decoder_offset(_ShiftingAutoencoder((0.5, -1.25)), dems)
    assert abs(row - 0.5) < 0.1 and abs(col + 1.25) < 0.1, (row, col)
    with pytest.raises(ConfigError):
        measure_decoder_offset(_ShiftingAutoencoder((0.0, 0.0)), [])


def test_shipped_cpu_weights_carry_their_decoder_offset():
    import json

    from findernet.models import WEIGHTS_DIR, load_model

    offset = load_model("cpu").config.decoder_offset
    card = json.loads((WEIGHTS_DIR / "cpu.json").read_text())
    assert list(offset) == card["decoder_offset"]["cells"] == card["config"]["decoder_offset"]
    assert math.hypot(*offset) > 0.5  # measured: max-pooling leaves the decoder's output about a cell off
