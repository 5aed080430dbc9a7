"""DistanceCNN.from_features (the banded, volume-free inference path) against the literal volume -> CNN."""

from __future__ import annotations

import logging

import pytest
import torch

from findernet.errors import ConfigError
from findernet.models import FinderNet, ModelConfig, difference

# Both paths are float32; only the order of the sums inside the convolutions differs.
TOLERANCE = 1e-4


def _features(model: FinderNet, count: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    size = model.config.latent_size
    latents = torch.rand(2 * count, model.config.latent_channels, size, size, generator=generator)
    with torch.no_grad():
        features = model.features(latents)
    return features[:count], features[count:]


@pytest.fixture(scope="module")
def cpu() -> FinderNet:
    torch.manual_seed(1)
    return FinderNet(ModelConfig.cpu()).eval()


def _cpu_row_bytes(model: FinderNet) -> int:
    """First-conv bytes per second-conv row of one cpu-config pair (the unit BLOCK_BYTES is counted in)."""
    return 4 * 30 * model.distance_cnn.convs[0].out_channels * 4


@pytest.mark.parametrize("rows_budget", [0, 3, 14, None], ids=["one-row-bands", "bands-of-3", "pairs-of-2", "default"])
def test_every_banding_gives_the_volume_distance(cpu, monkeypatch, rows_budget):
    if rows_budget is not None:  # 0: one row per band, one pair per group; 14: two whole pairs per group
        monkeypatch.setattr(difference, "BLOCK_BYTES", max(1, rows_budget * _cpu_row_bytes(cpu)))
    features_a, features_b = _features(cpu, 5)
    with torch.no_grad():
        reference = cpu.distance_cnn(cpu.difference(features_a, features_b))
        banded = cpu.distance_cnn.from_features(features_a, features_b)
    assert banded.shape == reference.shape == (5,)
    assert torch.allclose(banded, reference, rtol=0, atol=TOLERANCE)


def test_paper_shapes_give_the_volume_distance():
    torch.manual_seed(2)
    model = FinderNet(ModelConfig.paper()).eval()
    features_a, features_b = _features(model, 1)
    with torch.no_grad():
        reference = model.distance_cnn(model.difference(features_a, features_b))
        banded = model.distance_cnn.from_features(features_a, features_b)
    assert torch.allclose(banded, reference, rtol=0, atol=TOLERANCE)


def test_distance_takes_the_banded_path_only_without_autograd(cpu, monkeypatch):
    generator = torch.Generator().manual_seed(3)
    size = cpu.config.latent_size
    latent_a, latent_b = (torch.rand(4, 4, size, size, generator=generator) for _ in range(2))
    with torch.no_grad():
        inference = cpu.distance(latent_a, latent_b)
    training = cpu.distance(latent_a, latent_b)
    assert training.requires_grad
    assert torch.allclose(inference, training.detach(), rtol=0, atol=TOLERANCE)
    calls = []
    monkeypatch.setattr(
        cpu.distance_cnn, "from_features", lambda a, b, dtype: calls.append(len(a)) or torch.zeros(len(a))
    )
    with torch.inference_mode():
        assert cpu.distance(latent_a, latent_b).tolist() == [0.0] * 4
    cpu.distance(latent_a, latent_b)
    assert calls == [4]


def test_bfloat16_keeps_distances_close_and_training_in_float32(monkeypatch, caplog):
    torch.manual_seed(4)
    model = FinderNet(ModelConfig.cpu()).eval()
    generator = torch.Generator().manual_seed(5)
    size = model.config.latent_size
    latent_a, latent_b = (torch.rand(6, 4, size, size, generator=generator) for _ in range(2))
    with torch.no_grad():
        reference = model.distance(latent_a, latent_b)
    monkeypatch.setattr("findernet.models.finder.native_bfloat16", lambda device: False)
    with caplog.at_level(logging.WARNING, logger="findernet.models.finder"):
        assert model.set_precision("bfloat16") is model
    assert "slower than float32" in caplog.text
    with torch.no_grad():
        low = model.distance(latent_a, latent_b)
    assert not torch.equal(low, reference)  # the bfloat16 path ran
    assert torch.allclose(low, reference, rtol=1e-3, atol=0)  # 2e-5 measured on these weights
    training = model.distance(latent_a, latent_b)
    assert torch.allclose(training.detach(), reference, rtol=0, atol=TOLERANCE)


def test_an_unknown_precision_is_refused():
    model = FinderNet(ModelConfig.cpu())
    with pytest.raises(ConfigError, match="precision must be one of"):
        model.set_precision("float16")
    assert model.precision == "float32"
