"""The FinderNet model: DEM autoencoder, Differentiable Yaw Transformer, FeatureNet + Difference Layer CNN.

``ModelConfig.paper()`` has the seed's exact shapes (Tables 4, 5); ``ModelConfig.cpu()`` is the same
architecture on a 200 x 200 DEM at 0.25 m with a smaller difference volume, for real-time CPU use.
``load_model(name)`` returns the shipped weights (safetensors, inside the package).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from findernet.config import DEMConfig
from findernet.errors import CheckpointError, ConfigError, ShapeMismatchError
from findernet.models.autoencoder import Autoencoder
from findernet.models.difference import DifferenceLayer, DistanceCNN, FeatureNet
from findernet.models.dyt import VARIANTS, YawTransformer, magnitude_spectrum, to_polar

WEIGHTS_DIR = Path(__file__).resolve().parent.parent / "weights"
FORMAT = "findernet-model-1"


@dataclass(frozen=True)
class ModelConfig:
    """Every shape of the model; the DEM it consumes is ``dem`` (size must be a multiple of 4)."""

    name: str = "paper"
    dem: DEMConfig = field(default_factory=DEMConfig)
    hidden_channels: int = 16  # autoencoder, Table 4
    latent_channels: int = 4
    height_scale: float = 4.0  # DEM metres are divided by this before the encoder
    dyt: str = "spectral"  # "polar" (the paper's) or "spectral" (translation invariant)
    yaw_bins: int = 360
    polar_radii: int = 48
    dyt_window: int = 3
    feature_width: int = 32
    feature_stages: int = 2
    feature_channels: int = 10
    feature_grid: int = 32
    cnn_channels: tuple = (64, 32, 4)
    hidden: tuple = (100, 10)
    descriptor_rings: int = 16
    descriptor_harmonics: int = 8
    # DEM cells (row, col) by which the trained decoder displaces what it reconstructs; measured after
    # training (measure_decoder_offset) and compensated by closure on decoded DEMs.
    decoder_offset: tuple = (0.0, 0.0)

    def __post_init__(self):
        if self.dyt not in VARIANTS:
            raise ConfigError(f"ModelConfig: dyt must be one of {VARIANTS}, got {self.dyt!r}")
        if self.yaw_bins < 8 or self.dyt_window < 1 or self.polar_radii < 2:
            raise ConfigError("ModelConfig: yaw_bins >= 8, dyt_window >= 1 and polar_radii >= 2 required")
        object.__setattr__(self, "cnn_channels", tuple(self.cnn_channels))
        object.__setattr__(self, "hidden", tuple(self.hidden))
        object.__setattr__(self, "decoder_offset", tuple(float(v) for v in self.decoder_offset))
        if len(self.decoder_offset) != 2:
            raise ConfigError(f"ModelConfig: decoder_offset needs (row, col) cells, got {self.decoder_offset}")
        if len(self.cnn_channels) != 3:
            raise ConfigError(f"ModelConfig: cnn_channels needs 3 entries (Table 5), got {self.cnn_channels}")

    @classmethod
    def paper(cls, **overrides) -> ModelConfig:
        """The seed's shapes: DEM 500 x 500 at 0.1 m, latent 4 x 125 x 125, features 10 x 32 x 32,
        difference volume 10 x 1024 x 1024, CNN 64 x 510 x 510 -> 32 x 253 x 253 -> 4 x 127 x 127."""
        return replace(cls(), **overrides)

    @classmethod
    def cpu(cls, **overrides) -> ModelConfig:
        """Real-time CPU variant: DEM 200 x 200 at 0.25 m (same 50 x 50 m), latent 4 x 50 x 50,
        features 10 x 8 x 8, difference volume 10 x 64 x 64, CNN 32 -> 16 -> 4 channels."""
        base = cls(name="cpu", dem=DEMConfig(size=200, resolution=0.25), polar_radii=24, feature_width=16,
                   feature_grid=8, cnn_channels=(32, 16, 4), hidden=(100, 10))
        return replace(base, **overrides)

    @classmethod
    def named(cls, name: str) -> ModelConfig:
        if name not in ("cpu", "paper"):
            raise ConfigError(f"unknown model configuration {name!r}; known: cpu, paper")
        return cls.cpu() if name == "cpu" else cls.paper()

    @property
    def latent_size(self) -> int:
        return self.dem.size // 4

    def to_dict(self) -> dict:
        values = asdict(self)
        values["cnn_channels"] = list(self.cnn_channels)
        values["hidden"] = list(self.hidden)
        values["decoder_offset"] = list(self.decoder_offset)
        return values

    @classmethod
    def from_dict(cls, values: dict) -> ModelConfig:
        values = dict(values)
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"ModelConfig: unknown keys {unknown}")
        if "dem" in values:
            values["dem"] = DEMConfig.from_dict(values["dem"])
        return cls(**values)


class FinderNet(nn.Module):
    """The whole model; every method takes torch tensors and works batched (B pairs at once)."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig.cpu()
        self.autoencoder = Autoencoder(config.hidden_channels, config.latent_channels)
        self.yaw_transformer = YawTransformer(config.latent_size, config.dyt, config.yaw_bins, config.polar_radii,
                                              config.dyt_window)
        self.features = FeatureNet(config.latent_channels, config.feature_width, config.feature_stages,
                                   config.feature_channels, config.feature_grid)
        self.difference = DifferenceLayer()
        self.distance_cnn = DistanceCNN(config.feature_channels, config.feature_grid ** 2, config.cnn_channels,
                                        config.hidden)

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def _check_dems(self, dems: torch.Tensor) -> torch.Tensor:
        size = self.config.dem.size
        if dems.ndim == 3:
            dems = dems.unsqueeze(1)
        if dems.ndim != 4 or dems.shape[1] != 1 or dems.shape[-2:] != (size, size):
            raise ShapeMismatchError(
                f"DEM batch of shape {tuple(dems.shape)} does not fit the {self.config.name!r} model, which "
                f"expects B x 1 x {size} x {size} (DEMConfig(size={size}, resolution={self.config.dem.resolution})); "
                "rasterise with model.config.dem"
            )
        return dems

    def _check_latents(self, latents: torch.Tensor, what: str = "latent") -> None:
        shape = (self.config.latent_channels, self.config.latent_size, self.config.latent_size)
        if latents.ndim != 4 or tuple(latents.shape[1:]) != shape:
            raise ShapeMismatchError(
                f"{what} batch of shape {tuple(latents.shape)} does not fit the {self.config.name!r} model, "
                f"which expects B x {shape[0]} x {shape[1]} x {shape[2]}"
            )

    def encode(self, dems: torch.Tensor) -> torch.Tensor:
        """DEMs in metres (B x 1 x H x W, or B x H x W) -> latents B x C x H/4 x W/4."""
        dems = self._check_dems(dems)
        return self.autoencoder.encode(dems / self.config.height_scale)

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        """Latents -> reconstructed DEMs in metres, B x 1 x H x W."""
        self._check_latents(latents)
        return self.autoencoder.decode(latents) * self.config.height_scale

    def align(self, latent_a: torch.Tensor, latent_b: torch.Tensor):
        """(yaw of T_ab = relative_pose(pose_a, pose_b) in radians (B), A resampled into B's orientation).

        Pairs latent_a[i] with latent_b[i]; a single latent_a (1 x ...) is aligned onto every latent_b, its
        spectrum computed once (a query against its candidates).
        """
        self._check_latents(latent_a, "latent_a")
        self._check_latents(latent_b, "latent_b")
        if latent_a.shape[0] not in (1, latent_b.shape[0]):
            raise ShapeMismatchError(f"align compares pairs: latent_a holds {latent_a.shape[0]} latents, "
                                     f"latent_b {latent_b.shape[0]}; pass one latent_a or as many as latent_b")
        yaw, rotated, _ = self.yaw_transformer(latent_a, latent_b)
        return yaw, rotated

    def distance_aligned(self, rotated_a: torch.Tensor, latent_b: torch.Tensor,
                         features_b: torch.Tensor | None = None) -> torch.Tensor:
        """Distance (B) between yaw-aligned latents: FeatureNet -> Difference Layer -> Table 5 CNN.

        ``features_b`` = self.features(latent_b) when already computed (a database's features are reusable).
        Without autograd the volume is never materialised (``DistanceCNN.from_features``: same float32
        numbers, several times faster); training keeps the literal volume -> CNN graph.
        """
        if features_b is None:
            features_b = self.features(latent_b)
        features_a = self.features(rotated_a)
        if torch.is_grad_enabled():
            return self.distance_cnn(self.difference(features_a, features_b))
        return self.distance_cnn.from_features(features_a, features_b)

    def distance(self, latent_a: torch.Tensor, latent_b: torch.Tensor) -> torch.Tensor:
        """Learned distance (B), small = same place; aligns A onto B with the DYT first."""
        _, rotated = self.align(latent_a, latent_b)
        return self.distance_aligned(rotated, latent_b)

    def global_descriptor(self, latents: torch.Tensor) -> torch.Tensor:
        """Yaw- and translation-invariant descriptor (B x D, unit L2 norm) for FAISS candidate search.

        Polar-resampled log magnitude spectrum of the latent (translation invariant), averaged into
        rings, then the magnitude of its low angular harmonics (rotation invariant).
        """
        self._check_latents(latents)
        dyt = self.yaw_transformer
        polar = to_polar(magnitude_spectrum(latents, dyt.window_2d, log=True), dyt.spectral_grid)
        batch, channels, angles, radii = polar.shape
        rings = self.config.descriptor_rings
        polar = polar.reshape(batch, channels, angles, rings, radii // rings).mean(-1) if radii % rings == 0 \
            else nn.functional.adaptive_avg_pool2d(polar, (angles, rings))
        harmonics = torch.fft.rfft(polar, dim=2).abs()[:, :, : self.config.descriptor_harmonics]
        harmonics[:, :, 0] = harmonics[:, :, 0] / angles
        harmonics[:, :, 1:] = harmonics[:, :, 1:] * (2.0 / angles)
        flat = harmonics.flatten(1)
        return flat / flat.norm(dim=1, keepdim=True).clamp_min(1e-12)

    def forward(self, dems_a: torch.Tensor, dems_b: torch.Tensor) -> torch.Tensor:
        """Distance between two DEM batches (encode both, align, compare)."""
        return self.distance(self.encode(dems_a), self.encode(dems_b))


def _state_for_saving(model: FinderNet, half: bool) -> dict[str, torch.Tensor]:
    state = {}
    for key, value in model.state_dict().items():
        value = value.detach().cpu().contiguous()
        state[key] = value.half() if half and value.is_floating_point() else value
    return state


def save_weights(model: FinderNet, path, half: bool = False, extra: dict | None = None) -> Path:
    """Write the model's weights + its config (in the safetensors metadata). half=True stores fp16."""
    from safetensors.torch import save_file

    from findernet.runtime import __version__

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
_WEIGHT_FIELDS = ("name", "hidden_channels", "latent_channels", "height_scale", "feature_width", "feature_stages",
                  "feature_channels", "feature_grid", "cnn_channels", "hidden")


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
        raise CheckpointError(f"{path}: missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}, "
                              f"unexpected tensors {unexpected[:5]}")
    wrong = [f"{k} {tuple(tensors[k].shape)} != {tuple(v.shape)}" for k, v in expected.items()
             if tuple(tensors[k].shape) != tuple(v.shape)]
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
    return WEIGHTS_DIR / f"{name}.safetensors"


def load_model(name: str = "cpu", device: str = "cpu", weights=None) -> FinderNet:
    """The ``name`` configuration (cpu | paper) with its shipped weights (or ``weights``), in eval mode.

    The file must hold weights of that architecture (CheckpointError otherwise); the model's config is
    the file's, so ``model.config.dem`` rasterises DEMs exactly as during training.
    """
    expected = ModelConfig.named(name)
    path = weights if weights is not None else weights_path(name)
    tensors, metadata = read_weights(path)
    found = _file_config(path, metadata)
    differences = _config_differences(found, expected, strict=False)
    if differences:
        raise CheckpointError(f"{path}: config mismatch: " + "; ".join(differences))
    return _assign(FinderNet(found), tensors, path).to(device).eval()


def encode_dems(model: FinderNet, dems, batch_size: int = 32) -> np.ndarray:
    """Encode DEM objects (or H x W arrays) to latents: float32 numpy array B x C x h x w."""
    out = []
    with torch.no_grad():
        for start in range(0, len(dems), batch_size):
            chunk = [np.asarray(getattr(d, "heights", d), dtype=np.float32) for d in dems[start:start + batch_size]]
            batch = torch.from_numpy(np.stack(chunk)[:, None]).to(model.device)
            out.append(model.encode(batch).cpu().numpy())
    if not out:
        c, s = model.config.latent_channels, model.config.latent_size
        return np.zeros((0, c, s, s), dtype=np.float32)
    return np.concatenate(out)


def decode_latents(model: FinderNet, latents) -> np.ndarray:
    """The DEMs the autoencoder reconstructs from a B x C x h x w batch of latents (numpy or torch):
    float32 heights B x H x W, clamped at 0 like a rasterised DEM."""
    batch = latents if torch.is_tensor(latents) else torch.from_numpy(np.asarray(latents, dtype=np.float32))
    with torch.inference_mode():
        dems = model.decode(batch.to(model.device))
    return dems[:, 0].clamp_min(0.0).float().cpu().numpy()


def measure_decoder_offset(model: FinderNet, dems, batch_size: int = 32) -> tuple[float, float]:
    """Median shift (cells, row and col) from DEMs to their reconstructions: the decoded DEM holds the
    content of ``dem`` at p displaced by this offset. Registration as on decoded DEMs (low frequencies)."""
    from findernet.closure import ClosureConfig, phase_correlate

    limit = ClosureConfig().decoded_frequency_limit
    heights = [np.asarray(getattr(d, "heights", d), dtype=np.float32) for d in dems]
    if not heights:
        raise ConfigError("measure_decoder_offset needs at least one DEM")
    decoded = decode_latents(model, encode_dems(model, heights, batch_size))
    shifts = [phase_correlate(dec, raw, limit=limit)[0] for raw, dec in zip(heights, decoded, strict=True)]
    return tuple(float(v) for v in np.median(shifts, axis=0))


__all__ = ["ModelConfig", "FinderNet", "load_model", "encode_dems", "decode_latents", "measure_decoder_offset",
           "save_weights", "load_weights", "read_weights", "weights_path", "Autoencoder", "YawTransformer",
           "FeatureNet", "DifferenceLayer", "DistanceCNN"]
