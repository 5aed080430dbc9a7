"""Every shape of the FinderNet model, and the format tag of its weight files.

``ModelConfig.paper()`` has the seed's exact shapes (Tables 4, 5); ``ModelConfig.cpu()`` is the same
architecture on a 200 x 200 DEM at 0.25 m with a smaller difference volume, for real-time CPU use.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

from findernet.config import Config, DEMConfig
from findernet.errors import ConfigError
from findernet.models.dyt import VARIANTS

FORMAT = "findernet-model-1"
DESCRIPTORS = ("spectrum", "learned")


@dataclass(frozen=True)
class ModelConfig(Config):
    """Every shape of the model; the DEM it consumes is ``dem`` (size must be a multiple of 4)."""

    name: str = "paper"
    dem: DEMConfig = field(default_factory=DEMConfig)
    hidden_channels: int = 16  # autoencoder, Table 4
    latent_channels: int = 4
    height_scale: float = 4.0  # DEM metres are divided by this before the encoder
    dyt: str = "search"  # "polar" (the paper's), "spectral" or "search" (translation invariant; findernet.models.dyt)
    yaw_bins: int = 360
    polar_radii: int = 48
    dyt_window: int = 3
    feature_width: int = 32
    feature_stages: int = 2
    feature_channels: int = 10
    feature_grid: int = 32
    cnn_channels: tuple = (64, 32, 4)
    hidden: tuple = (100, 10)
    # global descriptor (findernet.models.descriptor): "spectrum" (hand-made: rings x harmonics per channel) or
    # "learned" (DescriptorHead: sectors x rings polar images, CNNs of width, a dim-vector), which the
    # descriptor training stage writes into the config of the weights it trains
    descriptor: str = "spectrum"
    descriptor_rings: int = 16
    descriptor_harmonics: int = 8
    descriptor_sectors: int = 60
    descriptor_width: int = 16
    descriptor_dim: int = 256
    # DEM cells (row, col) by which the trained decoder displaces what it reconstructs; measured after
    # training (train.measure_decoder_offset) and compensated by closure on decoded DEMs.
    decoder_offset: tuple = (0.0, 0.0)

    def __post_init__(self):
        if self.dyt not in VARIANTS:
            raise ConfigError(f"ModelConfig: dyt must be one of {VARIANTS}, got {self.dyt!r}")
        if self.descriptor not in DESCRIPTORS:
            raise ConfigError(f"ModelConfig: descriptor must be one of {DESCRIPTORS}, got {self.descriptor!r}")
        if min(self.descriptor_rings, self.descriptor_harmonics, self.descriptor_width, self.descriptor_dim) < 1:
            raise ConfigError("ModelConfig: descriptor rings, harmonics, width and dim must be >= 1")
        if self.descriptor_sectors < 8 or self.descriptor_sectors % 2:
            raise ConfigError(f"ModelConfig: descriptor_sectors must be even and >= 8, got {self.descriptor_sectors}")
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
        base = cls(
            name="cpu",
            dem=DEMConfig(size=200, resolution=0.25),
            polar_radii=24,
            feature_width=16,
            feature_grid=8,
            cnn_channels=(32, 16, 4),
            hidden=(100, 10),
        )
        return replace(base, **overrides)

    @classmethod
    def named(cls, name: str) -> ModelConfig:
        """The shipped configuration called ``name`` (cpu | paper)."""
        if name not in ("cpu", "paper"):
            raise ConfigError(f"unknown model configuration {name!r}; known: cpu, paper")
        return cls.cpu() if name == "cpu" else cls.paper()

    @property
    def latent_size(self) -> int:
        return self.dem.size // 4
