"""Weights round-trip through safetensors; every kind of bad checkpoint is a CheckpointError naming it."""

from __future__ import annotations

import json

import pytest
import torch
from safetensors.torch import save_file

from findernet.errors import CheckpointError
from findernet.models import FinderNet, ModelConfig, load_model, load_weights, read_weights, save_weights


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(3)
    return FinderNet(ModelConfig.cpu()).eval()


def test_round_trip_fp32_and_fp16(model, tmp_path):
    for half in (False, True):
        path = save_weights(model, tmp_path / f"w{half}.safetensors", half=half, extra={"epochs": 2})
        loaded = load_model("cpu", weights=path)
        tolerance = 1e-3 if half else 0.0
        for key, value in model.state_dict().items():
            assert torch.allclose(loaded.state_dict()[key], value, atol=tolerance, rtol=tolerance), key
        assert json.loads(read_weights(path)[1]["epochs"]) == 2


def test_truncated_file(model, tmp_path):
    path = save_weights(model, tmp_path / "w.safetensors")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(CheckpointError, match="truncated or corrupt"):
        load_model("cpu", weights=path)


def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_model("cpu", weights=tmp_path / "nope.safetensors")


def test_config_mismatch(model, tmp_path):
    path = save_weights(model, tmp_path / "w.safetensors")
    with pytest.raises(CheckpointError, match="config mismatch: name"):
        load_model("paper", weights=path)


def test_settings_that_do_not_shape_the_weights_come_from_the_file(tmp_path):
    torch.manual_seed(0)
    model = FinderNet(ModelConfig.cpu(dyt="polar"))
    path = save_weights(model, tmp_path / "polar.safetensors")
    assert load_model("cpu", weights=path).config.dyt == "polar"
    with pytest.raises(CheckpointError, match="config mismatch"):
        load_weights(FinderNet(ModelConfig.cpu()), path)  # exact loading (resuming training) stays strict


def _metadata(model):
    return {"format": "findernet-model-1", "config": json.dumps(model.config.to_dict())}


def test_missing_and_wrong_shaped_tensors(model, tmp_path):
    state = {k: v.contiguous() for k, v in model.state_dict().items()}
    missing = dict(state)
    del missing["distance_cnn.mlp.0.weight"]
    save_file(missing, str(tmp_path / "missing.safetensors"), metadata=_metadata(model))
    with pytest.raises(CheckpointError, match="missing tensors.*distance_cnn.mlp.0.weight"):
        load_model("cpu", weights=tmp_path / "missing.safetensors")
    wrong = dict(state)
    wrong["autoencoder.encoder.0.weight"] = torch.zeros(8, 1, 3, 3)
    save_file(wrong, str(tmp_path / "wrong.safetensors"), metadata=_metadata(model))
    with pytest.raises(CheckpointError, match="wrong tensor shapes: autoencoder.encoder.0.weight"):
        load_model("cpu", weights=tmp_path / "wrong.safetensors")


def test_foreign_safetensors_without_metadata(tmp_path):
    save_file({"x": torch.zeros(2)}, str(tmp_path / "foreign.safetensors"))
    with pytest.raises(CheckpointError, match="metadata format"):
        load_model("cpu", weights=tmp_path / "foreign.safetensors")
