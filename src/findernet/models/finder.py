"""The FinderNet module: DEM autoencoder, Differentiable Yaw Transformer, FeatureNet + Difference Layer CNN."""

from __future__ import annotations

import logging

import numpy as np
import torch
from torch import nn

from findernet.errors import ConfigError, ShapeMismatchError
from findernet.models.autoencoder import Autoencoder
from findernet.models.config import ModelConfig
from findernet.models.descriptor import DescriptorHead, spectrum_descriptor
from findernet.models.difference import PRECISIONS, DifferenceLayer, DistanceCNN, FeatureNet, native_bfloat16
from findernet.models.dyt import SCREEN_GRIDS, YawTransformer, magnitude_spectrum, to_polar

log = logging.getLogger(__name__)


RANKINGS = ("distance", "dyt", "combined")  # rank_pairs' orders: the learned distance, the search DYT's peak, or both
PEAK_WEIGHT = 0.5  # "combined": the learned distance less this much of the search DYT's correlation peak


class FinderNet(nn.Module):
    """The whole model; every method takes torch tensors and works batched (B pairs at once)."""

    def __init__(self, config: ModelConfig | None = None):
        super().__init__()
        self.config = config = config or ModelConfig.cpu()
        self.precision = "float32"  # the difference-volume CNN's arithmetic at inference (set_precision)
        self.autoencoder = Autoencoder(config.hidden_channels, config.latent_channels)
        self.yaw_transformer = YawTransformer(
            config.latent_size, config.dyt, config.yaw_bins, config.polar_radii, config.dyt_window
        )
        self.features = FeatureNet(
            config.latent_channels,
            config.feature_width,
            config.feature_stages,
            config.feature_channels,
            config.feature_grid,
        )
        self.difference = DifferenceLayer()
        self.distance_cnn = DistanceCNN(
            config.feature_channels, config.feature_grid**2, config.cnn_channels, config.hidden
        )
        if config.descriptor == "learned":
            self.descriptor_head = DescriptorHead(
                config.latent_channels,
                config.latent_size,
                config.descriptor_sectors,
                config.descriptor_rings,
                config.descriptor_width,
                config.descriptor_dim,
                self.yaw_transformer.window_2d,
            )

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device

    def set_precision(self, precision: str) -> FinderNet:
        """The arithmetic of the difference-volume CNN at inference: "float32" (default) or "bfloat16" (its first
        two convolutions, ``DistanceCNN.from_features``: faster on the paper shapes where the hardware has bfloat16
        dot products). Training always runs in float32."""
        if precision not in PRECISIONS:
            raise ConfigError(f"precision must be one of {sorted(PRECISIONS)}, got {precision!r}")
        if precision == "bfloat16" and not native_bfloat16(self.device):
            log.warning("this CPU has no bfloat16 dot products (AVX512-BF16 / AMX): bfloat16 runs slower than float32")
        self.precision = precision
        return self

    def _check_dems(self, dems: torch.Tensor) -> torch.Tensor:
        size = self.config.dem.size
        if dems.ndim == 3:
            dems = dems.unsqueeze(1)
        if dems.ndim != 4 or dems.shape[1] != 1 or dems.shape[-2:] != (size, size):
            raise ShapeMismatchError(
                f"DEM batch of shape {tuple(dems.shape)} does not fit the {self.config.name!r} model, which "
                f"expects B x 1 x {size} x {size} (DEMConfig(size={size}, resolution={self.config.dem.resolution})); "
                "rasterize with model.config.dem"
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

    def decode_array(self, latents: torch.Tensor) -> np.ndarray:
        """``decode`` without autograd, as a float32 numpy array B x H x W (``Autoencoder.decode_array``)."""
        self._check_latents(latents)
        return self.autoencoder.decode_array(latents) * np.float32(self.config.height_scale)

    def align(self, latent_a: torch.Tensor, latent_b: torch.Tensor, coarse: torch.Tensor | None = None):
        """(yaw of T_ab = relative_pose(pose_a, pose_b) in radians (B), A resampled into B's orientation).

        Pairs latent_a[i] with latent_b[i]; a single latent_a (1 x ...) is aligned onto every latent_b, its
        spectrum computed once (a query against its candidates). ``coarse``: ``screen``'s peaks of these pairs, if
        computed (the search DYT then does not compute them again).
        """
        self._check_pair(latent_a, latent_b)
        yaw, rotated, _ = self.yaw_transformer(latent_a, latent_b, coarse)
        return yaw, rotated

    def align_scored(self, latent_a: torch.Tensor, latent_b: torch.Tensor, coarse: torch.Tensor | None = None):
        """(``align``'s yaw B, the search DYT's correlation peak at that yaw B; large = alike): a similarity without
        the distance head, for pairs the head was not trained on (between drones). A single latent_a may face any
        number of latent_b at once: the search takes them in small batches, A's turns computed once."""
        if self.config.dyt != "search":
            raise ConfigError(f"align_scored needs the search DYT; these weights have the {self.config.dyt!r} one")
        self._check_pair(latent_a, latent_b)
        yaw, _, peak = self.yaw_transformer.search_peaks(latent_a, latent_b, coarse)
        return yaw, peak

    def screen(self, latent_a: torch.Tensor, latent_b: torch.Tensor, keep: int, grid: str = "search"):
        """The ``keep`` latent_b most alike one latent_a (1 x ...) by the search DYT's coarse stage alone, on one of
        ``SCREEN_GRIDS`` (``YawTransformer.coarse_peaks``: the best of its turns' peaks, whatever the yaw and offset),
        the cheap second look that screens a deep descriptor list: (their indices, most alike first; on the "search"
        grid their coarse peaks K x keep, which ``align``, ``align_scored`` and ``rank_pairs`` take as ``coarse`` not to
        compute them again, else None)."""
        self._check_pair(latent_a, latent_b)
        if latent_a.shape[0] != 1:
            raise ShapeMismatchError(f"screen compares one latent_a with many latent_b, got {latent_a.shape[0]}")
        if grid not in SCREEN_GRIDS:
            raise ConfigError(f"screen: grid is one of {tuple(SCREEN_GRIDS)}, got {grid!r}")
        coarse = self.yaw_transformer.coarse_peaks(latent_a, latent_b, grid)
        order = torch.argsort(coarse.amax(dim=0), descending=True, stable=True)[:keep]
        return order, coarse[:, order] if grid == "search" else None

    def rank_pairs(
        self, latent_a: torch.Tensor, latent_b: torch.Tensor, by: str = "distance", coarse: torch.Tensor | None = None
    ):
        """(yaw B, re-ranking distance B, small = alike) of ``align``'s pairs (``DetectionConfig.rerank``): the learned
        distance after alignment; with ``by`` "dyt" minus the search DYT's correlation peak; with "combined" the
        learned distance less ``PEAK_WEIGHT`` times that peak (the search computes both at once); ``coarse`` as for
        ``align``."""
        if by == "dyt":
            yaw, peak = self.align_scored(latent_a, latent_b, coarse)
            return yaw, -peak
        if by == "combined":
            if self.config.dyt != "search":
                raise ConfigError(f"rank_pairs 'combined' needs the search DYT; these weights have {self.config.dyt!r}")
            self._check_pair(latent_a, latent_b)
            yaw, rotated, _, peak = self.yaw_transformer.search(latent_a, latent_b, coarse)
            return yaw, self.distance_aligned(rotated, latent_b) - PEAK_WEIGHT * peak
        if by not in RANKINGS:
            raise ConfigError(f"rank_pairs: by is one of {RANKINGS}, got {by!r}")
        yaw, rotated = self.align(latent_a, latent_b, coarse)
        return yaw, self.distance_aligned(rotated, latent_b)

    def _check_pair(self, latent_a: torch.Tensor, latent_b: torch.Tensor) -> None:
        self._check_latents(latent_a, "latent_a")
        self._check_latents(latent_b, "latent_b")
        if latent_a.shape[0] not in (1, latent_b.shape[0]):
            raise ShapeMismatchError(
                f"align compares pairs: latent_a holds {latent_a.shape[0]} latents, "
                f"latent_b {latent_b.shape[0]}; pass one latent_a or as many as latent_b"
            )

    def distance_aligned(
        self, rotated_a: torch.Tensor, latent_b: torch.Tensor, features_b: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Distance (B) between yaw-aligned latents: FeatureNet -> Difference Layer -> Table 5 CNN.

        ``features_b`` = self.features(latent_b) when already computed (a database's features are reusable).
        Without autograd the volume is never materialised (``DistanceCNN.from_features``: same float32
        numbers, several times faster) and its convolutions run in ``self.precision``; training keeps the
        literal volume -> CNN graph in float32.
        """
        if features_b is None:
            features_b = self.features(latent_b)
        features_a = self.features(rotated_a)
        if torch.is_grad_enabled():
            return self.distance_cnn(self.difference(features_a, features_b))
        return self.distance_cnn.from_features(features_a, features_b, PRECISIONS[self.precision])

    def distance(self, latent_a: torch.Tensor, latent_b: torch.Tensor) -> torch.Tensor:
        """Learned distance (B), small = same place; aligns A onto B with the DYT first."""
        _, rotated = self.align(latent_a, latent_b)
        return self.distance_aligned(rotated, latent_b)

    def global_descriptor(self, latents: torch.Tensor) -> torch.Tensor:
        """Yaw-invariant descriptor (B x D, unit L2 norm) for FAISS candidate search: the learned head's when
        the weights have one (``config.descriptor``), else the hand-made spectrum descriptor (translation invariant
        too); findernet.models.descriptor."""
        self._check_latents(latents)
        if self.config.descriptor == "learned":
            return self.descriptor_head(latents)
        dyt = self.yaw_transformer
        polar = to_polar(magnitude_spectrum(latents, dyt.window_2d, log=True), dyt.spectral_grid)
        return spectrum_descriptor(polar, self.config.descriptor_rings, self.config.descriptor_harmonics)

    def forward(self, dems_a: torch.Tensor, dems_b: torch.Tensor) -> torch.Tensor:
        """Distance between two DEM batches (encode both, align, compare)."""
        return self.distance(self.encode(dems_a), self.encode(dems_b))
