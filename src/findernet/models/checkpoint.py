"""Weight files of the model: safetensors with the config in their metadata, and the weights shipped in the package.

``load_model(name)`` returns the shipped weights of the ``cpu`` or ``paper`` configuration in eval mode.
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from findernet.errors import CheckpointError, ConfigError
from findernet.models.config import FORMAT, ModelConfig
from findernet.models.finder import FinderNet
from findernet.runtime import __version__

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"


def _state_for_saving(model: FinderNet, half: bool) -> dict[str, torch.Tensor]:
    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu().contiguous()
        state[key] = value.half() if half and value.is_floating_point() else value
    return state


def save_weights(model: FinderNet, path, half: bool = False, extra: dict | None = None) -> Path:
    """Write the model's weights + its config (in the safetensors metadata). half=True stores fp16."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    metadata = {"format": FORMAT, "config": json.dumps(model.config.to_dict()), "findernet_version": __version__}
    for key, value in (extra or {}).items():
        metadata[key] = value if isinstance(value, str) else json.dumps(value)
    save_file(_state_for_saving(model, half), str(path), metadata=metadata)
    return path


def read_weights(path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    """(tensors, metadata) of a findernet safetensors file; CheckpointError on anything unreadable."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: weights file does not exist")
    try:
        with safe_open(str(path), framework="pt") as handle:
            metadata = handle.metadata() or {}
            tensors = {key: handle.get_tensor(key) for key in handle.keys()}
    except Exception as exc:  # safetensors raises several types for truncated / corrupt headers
        raise CheckpointError(f"{path}: not a readable safetensors file (truncated or corrupt?): {exc}") from exc
    if metadata.get("format") != FORMAT:
        raise CheckpointError(f"{path}: metadata format is {metadata.get('format')!r}, expected {FORMAT!r}")
    return tensors, metadata


# What the weights are tied to; the rest (DYT variant, descriptor, DEM height settings) comes from the file.
_WEIGHT_FIELDS = (
    "name",
    "hidden_channels",
    "latent_channels",
    "height_scale",
    "feature_width",
    "feature_stages",
    "feature_channels",
    "feature_grid",
    "cnn_channels",
    "hidden",
)


def _config_differences(found: ModelConfig, expected: ModelConfig, strict: bool) -> list[str]:
    a, b = found.to_dict(), expected.to_dict()
    if strict:
        keys = list(a)
    else:
        keys = list(_WEIGHT_FIELDS)
        a.update(dem_grid=(found.dem.size, found.dem.resolution))
        b.update(dem_grid=(expected.dem.size, expected.dem.resolution))
        keys.append("dem_grid")
    return [f"{key}: file {a[key]!r} vs expected {b[key]!r}" for key in keys if a[key] != b[key]]


def _file_config(path, metadata: dict) -> ModelConfig:
    try:
        return ModelConfig.from_dict(json.loads(metadata["config"]))
    except (KeyError, ValueError, TypeError, ConfigError) as exc:
        raise CheckpointError(f"{path}: config metadata missing or invalid: {exc}") from exc


def _assign(model: FinderNet, tensors: dict, path) -> FinderNet:
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    if missing or unexpected:
        raise CheckpointError(
            f"{path}: missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}, "
            f"unexpected tensors {unexpected[:5]}"
        )
    wrong = [
        f"{k} {tuple(tensors[k].shape)} != {tuple(v.shape)}"
        for k, v in expected.items()
        if tuple(tensors[k].shape) != tuple(v.shape)
    ]
    if wrong:
        raise CheckpointError(f"{path}: wrong tensor shapes: " + "; ".join(wrong[:5]))
    bad = [k for k, v in tensors.items() if v.is_floating_point() and not torch.isfinite(v).all()]
    if bad:
        raise CheckpointError(f"{path}: non-finite values in {bad[:5]}")
    model.load_state_dict({k: tensors[k].to(v.dtype) for k, v in expected.items()})
    return model


def load_weights(model: FinderNet, path) -> FinderNet:
    """Load a safetensors file into ``model`` (its config must equal the file's exactly, as when resuming
    training); every mismatch is a CheckpointError naming it."""
    tensors, metadata = read_weights(path)
    differences = _config_differences(_file_config(path, metadata), model.config, strict=True)
    if differences:
        raise CheckpointError(f"{path}: config mismatch: " + "; ".join(differences))
    return _assign(model, tensors, path)


def weights_path(name: str) -> Path:
    """The shipped weights file of the ``name`` configuration, inside the package."""
    return WEIGHTS_DIR / f"{name}.safetensors"


def load_model(name: str = "cpu", device: str = "cpu", weights=None, precision: str = "float32") -> FinderNet:
    """The ``name`` configuration (cpu | paper) with its shipped weights (or ``weights``), in eval mode, its
    difference-volume CNN in ``precision`` (``FinderNet.set_precision``).

    The file must hold weights of that architecture (CheckpointError otherwise); the model's config is
    the file's, so ``model.config.dem`` rasterizes DEMs exactly as during training.
    """
    path = weights if weights is not None else weights_path(name)
    tensors, metadata = read_weights(path)
    found = _architecture_checked(path, metadata, ModelConfig.named(name))
    return _assign(FinderNet(found), tensors, path).to(device).eval().set_precision(precision)


def weights_config(path, expected: ModelConfig) -> ModelConfig:
    """The config ``path`` was saved with (its DYT, descriptor, DEM height settings), its architecture that of
    ``expected`` (CheckpointError otherwise)."""
    return _architecture_checked(path, read_weights(path)[1], expected)


def _architecture_checked(path, metadata: dict, expected: ModelConfig) -> ModelConfig:
    found = _file_config(path, metadata)
    differences = _config_differences(found, expected, strict=False)
    if differences:
        raise CheckpointError(f"{path}: config mismatch: " + "; ".join(differences))
    return found
