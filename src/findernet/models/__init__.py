"""The FinderNet model: DEM autoencoder, Differentiable Yaw Transformer, FeatureNet + Difference Layer CNN.

The package front: ``config`` (ModelConfig), ``finder`` (the FinderNet module), ``checkpoint`` (weight files,
``load_model(name)`` for the shipped safetensors weights inside the package) and ``inference`` (numpy batches).
"""

from findernet.models.autoencoder import Autoencoder
from findernet.models.checkpoint import (
    WEIGHTS_DIR,
    load_model,
    load_weights,
    read_weights,
    save_weights,
    weights_config,
    weights_path,
)
from findernet.models.config import FORMAT, ModelConfig
from findernet.models.difference import DifferenceLayer, DistanceCNN, FeatureNet
from findernet.models.dyt import YawTransformer
from findernet.models.finder import FinderNet
from findernet.models.inference import decode_latents, encode_dems

__all__ = [
    "FORMAT",
    "WEIGHTS_DIR",
    "ModelConfig",
    "FinderNet",
    "load_model",
    "encode_dems",
    "decode_latents",
    "save_weights",
    "load_weights",
    "read_weights",
    "weights_config",
    "weights_path",
    "Autoencoder",
    "YawTransformer",
    "FeatureNet",
    "DifferenceLayer",
    "DistanceCNN",
]
