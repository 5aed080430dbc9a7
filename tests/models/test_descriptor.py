"""Both global descriptors are unit vectors that a yaw of the latent does not change; the learned one round-trips."""

from __future__ import annotations

import pytest
import torch

from findernet.errors import ConfigError
from findernet.models import FinderNet, ModelConfig, load_model, save_weights


@pytest.fixture(scope="module")
def learned():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.cpu(descriptor="learned")).eval()


@pytest.mark.parametrize("kind", ["spectrum", "learned"])
def test_a_half_turn_of_the_latent_leaves_the_descriptor_and_a_quarter_turn_nearly(kind, learned):
    """Exact for a shift by a multiple of the learned head's pooled angle step (a half turn: 30 of its 60
    sectors); a quarter turn (15 sectors, half a step after its stride-2 convolution) only nearly."""
    model = learned if kind == "learned" else FinderNet(ModelConfig.cpu()).eval()
    latents = torch.rand(4, 4, 50, 50)
    with torch.no_grad():
        base = model.global_descriptor(latents)
        half = model.global_descriptor(torch.rot90(latents, 2, dims=(2, 3)))
        quarter = model.global_descriptor(torch.rot90(latents, 1, dims=(2, 3)))
    assert torch.allclose(half, base, atol=1e-5)
    assert (quarter * base).sum(1).min() > 0.995
    assert torch.allclose(base.norm(dim=1), torch.ones(4))


def test_the_learned_head_tells_two_places_apart_less_than_itself(learned):
    """Not trained: still a function of the content (two random latents differ, a latent equals itself)."""
    latents = torch.rand(2, 4, 50, 50)
    with torch.no_grad():
        a, b = learned.global_descriptor(latents)
    assert float(a @ b) < 1 - 1e-4


def test_the_weights_file_says_which_descriptor_it_carries(learned, tmp_path):
    path = save_weights(learned, tmp_path / "learned.safetensors")
    loaded = load_model("cpu", weights=path)
    assert loaded.config.descriptor == "learned"
    latents = torch.rand(3, 4, 50, 50)
    with torch.no_grad():
        assert torch.equal(loaded.global_descriptor(latents), learned.global_descriptor(latents))


@pytest.mark.parametrize(
    "bad", [{"descriptor": "netvlad"}, {"descriptor_sectors": 7}, {"descriptor_sectors": 61}, {"descriptor_dim": 0}]
)
def test_bad_descriptor_settings_are_config_errors(bad):
    with pytest.raises(ConfigError):
        ModelConfig.cpu(**bad)
