"""DYT ablation (seed 7.5.1, Fig 9): yaw error of the Differentiable Yaw Transformer on real pairs.

Two sets, each run through every DYT variant (``polar``: the paper's sensor-centred polar correlation;
``spectral``: the translation-invariant magnitude-spectrum correlation; ``search``: every yaw scored by the
translation-invariant cross-correlation peak) on the model's latents:
- revisit pairs: scans < 4 m apart (more than ``exclusion`` frames apart in time when the sequence has
  such revisits, else any two distinct scans), ground-truth yaw from the poses;
- synthetic: one scan and the same scan turned by a known yaw (0, 45, 90, 135, 180, 270 deg and random).
The ground truth is the yaw of T_ab between the two *canonical* frames, C_a . T_ab . inv(C_b), so the
levelling of each scan is accounted for. The headline ``yaw_error_deg`` is the revisit pairs' mean
absolute error for the model's configured variant.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch
from tqdm import tqdm

from findernet.errors import ConfigError, NoGroundPlaneError, SequenceError
from findernet.geometry import relative_pose, revisit_pairs, rpy_matrix, se3, se3_inverse, transform_points
from findernet.io import Sequence
from findernet.models import FinderNet, ModelConfig, load_model, weights_path
from findernet.models.dyt import VARIANTS, YawTransformer

SYNTHETIC_YAWS_DEG = (0.0, 45.0, 90.0, 135.0, 180.0, 270.0)


def yaw_of(transform: np.ndarray) -> float:
    """Yaw (radians) of the rotation part of a transform: the heading of its rotated x axis."""
    return float(np.arctan2(transform[1, 0], transform[0, 0]))


def choose_pairs(sequence: Sequence, n: int, rng: np.random.Generator, max_distance: float, exclusion: int):
    """(pairs M x 2, kind): revisits beyond ``exclusion`` frames when there are any, else nearby scans."""
    positions = sequence.positions
    pairs = revisit_pairs(positions, max_distance, exclusion)
    kind = f"revisit (< {max_distance:g} m, > {exclusion} frames apart)"
    if len(pairs) == 0:
        pairs = revisit_pairs(positions, max_distance, 0)
        kind = f"nearby (< {max_distance:g} m, no revisit in this sequence)"
    if len(pairs) == 0:
        raise SequenceError(f"{sequence.root}: no two scans are closer than {max_distance} m")
    if len(pairs) > n:
        pairs = pairs[np.sort(rng.choice(len(pairs), n, replace=False))]
    return pairs, kind


def _errors_deg(estimate: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.degrees(np.abs((np.asarray(estimate) - np.asarray(truth) + np.pi) % (2 * np.pi) - np.pi))


def _summary(errors: np.ndarray) -> dict:
    if len(errors) == 0:
        return {"n": 0}
    return {
        "n": int(len(errors)),
        "mean_deg": float(errors.mean()),
        "median_deg": float(np.median(errors)),
        "p95_deg": float(np.percentile(errors, 95)),
        "max_deg": float(errors.max()),
        "within_1deg": float((errors <= 1.0).mean()),
        "within_5deg": float((errors <= 5.0).mean()),
        "over_90deg": int((errors > 90.0).sum()),
    }


class _Front:
    """Canonicalize + rasterize scans once each, encoding them with the model."""

    def __init__(self, sequence: Sequence, model, device):
        from findernet.dem import dem_from_points

        self.sequence, self.model, self.device = sequence, model, device
        self.dem_from_points = dem_from_points
        self.cache: dict = {}

    def latent(self, key, points: np.ndarray):
        """(latent 1 x C x h x w, sensor -> canonical transform), cached under ``key``."""
        if key not in self.cache:
            canonical, dem = self.dem_from_points(points, self.model.config.dem)
            with torch.no_grad():
                latent = self.model.encode(torch.from_numpy(dem.heights)[None, None].to(self.device))
            self.cache[key] = (latent, canonical.transform)
        return self.cache[key]


def _align_variants(model, latent_a, latent_b) -> dict:
    """Run every DYT variant on the same latents: {variant: (yaw, rotated A, softmax response)}."""
    out = {}
    for variant in VARIANTS:
        config = replace(model.config, dyt=variant)
        dyt = YawTransformer(config.latent_size, variant, config.yaw_bins, config.polar_radii, config.dyt_window)
        with torch.no_grad():
            out[variant] = dyt.to(latent_a.device)(latent_a, latent_b)
    return out


@dataclass(frozen=True)
class DytResult:
    """The experiment's report and its seed Fig 9 examples (``examples``: per example the label, latents A, B
    and A after the DYT as channel means, each variant's response over yaw, the estimate and the truth)."""

    report: dict
    examples: list[dict]


def _load(model: str, weights, device: str, seed: int) -> tuple[FinderNet, str]:
    """(network, what the report calls its weights): ``weights``, else the shipped ones, else a seeded random
    initialization (a configuration without shipped weights still gets its DYT measured)."""
    if weights is not None or weights_path(model).is_file():
        return load_model(model, device, weights=weights), str(weights or weights_path(model))
    torch.manual_seed(seed)
    network = FinderNet(ModelConfig.named(model)).to(device).eval()
    return network, f"random initialization (torch seed {seed}): no shipped weights"


def run_dyt_experiment(
    sequence_path,
    pairs: int = 100,
    model: str = "cpu",
    weights=None,
    seed: int = 0,
    max_distance: float = 4.0,
    exclusion: int = 50,
    synthetic: int = 20,
    device: str = "cpu",
    progress: bool = True,
) -> DytResult:
    """Measure every DYT variant of the ``model`` configuration (its ``weights``, else the shipped ones, else a
    seeded random initialization) on revisit pairs and known yaws."""
    if pairs < 1 or synthetic < 0:
        raise ConfigError(f"pairs must be >= 1 and synthetic >= 0, got {pairs}, {synthetic}")
    sequence = Sequence.open(sequence_path)
    poses = sequence.require_poses()
    network, weights_used = _load(model, weights, device, seed)
    rng = np.random.default_rng(seed)
    chosen, kind = choose_pairs(sequence, pairs, rng, max_distance, exclusion)
    front = _Front(sequence, network, device)
    results = {"revisit": [], "synthetic": []}  # (truth, {variant: yaw}) per pair
    examples = []
    skipped = 0
    for i, j in tqdm(chosen, desc="DYT revisit pairs", disable=not progress):
        try:
            latent_a, c_a = front.latent(int(i), sequence.scan(int(i)))
            latent_b, c_b = front.latent(int(j), sequence.scan(int(j)))
        except NoGroundPlaneError:
            skipped += 1
            continue
        truth = yaw_of(c_a @ relative_pose(poses[i], poses[j]) @ se3_inverse(c_b))
        aligned = _align_variants(network, latent_a, latent_b)
        results["revisit"].append((truth, {v: float(r[0]) for v, r in aligned.items()}))
        if len(examples) < 1:
            examples.append(_example(f"revisit {i}-{j}", latent_a, latent_b, aligned, network.config.dyt, truth))
    scans = rng.choice(len(sequence), min(len(sequence), max(1, synthetic)), replace=False) if synthetic else []
    for n, k in enumerate(tqdm(scans, desc="DYT synthetic yaws", disable=not progress)):
        yaw_deg = SYNTHETIC_YAWS_DEG[n] if n < len(SYNTHETIC_YAWS_DEG) else float(rng.uniform(0, 360))
        turn = se3(rpy_matrix(0.0, 0.0, np.radians(yaw_deg)))
        points = sequence.scan(int(k))
        try:
            latent_b, c_b = front.latent(int(k), points)
            latent_a, c_a = front.latent(("turned", int(k), yaw_deg), transform_points(turn, points))
        except NoGroundPlaneError:
            skipped += 1
            continue
        truth = yaw_of(c_a @ turn @ se3_inverse(c_b))  # points of b turned into a: T_ab = turn
        aligned = _align_variants(network, latent_a, latent_b)
        results["synthetic"].append((truth, {v: float(r[0]) for v, r in aligned.items()}))
        if yaw_deg in (90.0, 180.0):
            examples.append(
                _example(f"synthetic {yaw_deg:g} deg", latent_a, latent_b, aligned, network.config.dyt, truth)
            )
    variants = {}
    for variant in VARIANTS:
        variants[variant] = {}
        for name, rows in results.items():
            errors = _errors_deg([r[1][variant] for r in rows], [r[0] for r in rows])
            variants[variant][name] = _summary(errors)
    headline = variants[network.config.dyt]["revisit"]
    if headline["n"] == 0:
        raise SequenceError(f"{sequence_path}: no pair could be canonicalized (no ground plane)")
    report = {
        "sequence": str(sequence_path),
        "config": model,
        "n": headline["n"],
        "yaw_error_deg": headline["mean_deg"],
        "yaw_error_deg_p95": headline["p95_deg"],
        "yaw_error_deg_median": headline["median_deg"],
        "default_variant": network.config.dyt,
        "variants": variants,
        "pairs": kind,
        "n_synthetic": len(results["synthetic"]),
        "skipped_scans": skipped,
        "weights": weights_used,
        "seed": seed,
        "yaw_bins": network.config.yaw_bins,
        "ground_truth": "yaw of C_a . relative_pose(pose_a, pose_b) . inv(C_b) (canonical frames)",
        "seed_paper_yaw_error_deg": 3.12,
    }
    return DytResult(report, examples)


def _example(label, latent_a, latent_b, aligned, variant, truth) -> dict:
    yaw, rotated, _ = aligned[variant]
    return {
        "label": label,
        "a": latent_a[0].mean(0).cpu().numpy(),
        "b": latent_b[0].mean(0).cpu().numpy(),
        "rotated": rotated[0].mean(0).cpu().numpy(),
        "responses": {v: r[2][0].cpu().numpy() for v, r in aligned.items()},
        "yaw": float(yaw[0]),
        "truth": truth,
    }
