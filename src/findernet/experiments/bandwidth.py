"""Bandwidth experiment (seed 7.5.2, Table 6): bytes per keyframe of each representation robots could send.

Representations, per scan, on the same frames:
- ``raw``: the point cloud as stored (N x 4 float32, a KITTI .bin);
- ``range_image``: spherical projection (64 x 1024 HDL-64E layout, nearest return per pixel) as uint16
  centimetres, zstd level 19;
- ``dem``: the model's DEM as uint8 heights in 0.1 m steps, zstd level 19 (``dem_paper_grid``: the same
  on the seed's 500 x 500 x 0.1 m grid, the figure the issue quotes);
- ``latent_fp32``: the encoder's latent as float32 (what an uncompressed embedding costs);
- ``latent_wire``: the whole wire message (``findernet.multirobot.wire``: header, canonicalization,
  quantized latent, zstd, CRC) at ``bits`` bits per value.

Detection quality with the wire latent vs the float latent: P1 AP (docs/evaluation.md, in memory, top-k
descriptor candidates re-ranked by the learned distance, identical for every variant) on a sequence
with revisits (``ap_sequence``, default the byte sequence itself when it has revisits).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import zstandard
from tqdm import tqdm

from findernet.canonical import canonicalize
from findernet.config import CanonicalConfig, DEMConfig
from findernet.dem import dem_from_points, rasterize
from findernet.eval.metrics import POSITIVE_M, Exclusion, evaluate_top1, ground_truth_distances
from findernet.io import Sequence
from findernet.models import FinderNet, encode_dems
from findernet.multirobot import wire
from findernet.retrieval import best_matches

HDL64_FOV_DEG = (2.0, -24.8)  # up, down
ZSTD_LEVEL = 19


def _zstd(data: bytes) -> int:
    return len(zstandard.ZstdCompressor(level=ZSTD_LEVEL).compress(data))


def range_image(points: np.ndarray, rows: int = 64, cols: int = 1024, fov_deg=HDL64_FOV_DEG) -> np.ndarray:
    """rows x cols uint16 range image in centimetres (0 = no return), the nearest return per pixel."""
    xyz = np.asarray(points, dtype=np.float64)[:, :3]
    distance = np.linalg.norm(xyz, axis=1)
    keep = distance > 0.1
    xyz, distance = xyz[keep], distance[keep]
    up, down = np.radians(fov_deg[0]), np.radians(fov_deg[1])
    elevation = np.arcsin(np.clip(xyz[:, 2] / distance, -1.0, 1.0))
    azimuth = np.arctan2(xyz[:, 1], xyz[:, 0])
    row = np.clip(np.floor((up - elevation) / (up - down) * rows), 0, rows - 1).astype(np.int64)
    col = np.clip(np.floor((np.pi - azimuth) / (2 * np.pi) * cols), 0, cols - 1).astype(np.int64)
    centimetres = np.clip(np.rint(distance * 100.0), 1, 65535).astype(np.uint16)
    image = np.full(rows * cols, 65535, dtype=np.uint16)
    np.minimum.at(image, row * cols + col, centimetres)
    image[image == 65535] = 0
    return image.reshape(rows, cols)


def dem_bytes(heights: np.ndarray, step: float = 0.1) -> int:
    """A DEM as uint8 heights in ``step`` metres, zstd level 19."""
    return _zstd(np.clip(np.rint(np.asarray(heights) / step), 0, 255).astype(np.uint8).tobytes())


def wire_latents(latents: np.ndarray, bits: int, robot: str = "bandwidth") -> tuple[np.ndarray, np.ndarray]:
    """(message sizes, decoded latents) of every latent sent through the wire format at ``bits``."""
    sizes, decoded = [], []
    for k, latent in enumerate(latents):
        message = wire.encode(wire.KeyframeMessage(robot, k, 0.0, latent), bits)
        sizes.append(len(message))
        decoded.append(wire.decode(message).latent)
    return np.array(sizes), np.stack(decoded)


# The experiment compares representations of the same scans: every scan is levelled, an ambiguous ground too.
LEVEL_EVERY_SCAN = CanonicalConfig(refuse_ambiguous=False)


def _front_end(model: FinderNet, sequence: Sequence, indices, desc: str):
    """(DEMs, latents) of the chosen scans, in order."""
    dems = [
        dem_from_points(sequence.scan(k), model.config.dem, LEVEL_EVERY_SCAN)[1]
        for k in tqdm(indices, desc=desc, unit="scan")
    ]
    return dems, encode_dems(model, dems)


def _ap(model, latents, positions, allowed, top_k, desc) -> float:
    index, distance = best_matches(model, latents, allowed, top_k, progress=True, desc=desc)
    return float(evaluate_top1(index, distance, positions, allowed).summary()["ap_p1"])


def run_bandwidth(
    sequence_dir,
    model: FinderNet,
    scans: int = 100,
    bits: int = wire.DEFAULT_BITS,
    bits_sweep=(8, 6, 4, 3, 2),
    ap_sequence=None,
    ap_stride: int = 1,
    ap_max_frames: int | None = None,
    exclusion: Exclusion = Exclusion(),
    top_k: int = 5,
    weights: str = "",
    budget: int = 2048,
) -> dict:
    """Bytes per keyframe of every representation on ``scans`` scans of ``sequence_dir``, and P1 AP of
    the wire latent vs the float latent on ``ap_sequence`` (default: ``sequence_dir`` if it has revisits)."""
    sequence = Sequence.open(sequence_dir)
    indices = list(range(min(int(scans), len(sequence))))
    sweep = sorted({int(b) for b in (*bits_sweep, bits)}, reverse=True)
    raw, ranges, paper_dems, dems = [], [], [], []
    paper_grid = DEMConfig()
    for k in tqdm(indices, desc="representations", unit="scan"):
        points = sequence.scan(k)
        raw.append(
            Path(sequence.scan_paths[k]).stat().st_size
            if sequence.scan_paths[k].suffix == ".bin"
            else points.astype(np.float32).nbytes
        )
        ranges.append(_zstd(range_image(points).tobytes()))
        canonical = canonicalize(points, LEVEL_EVERY_SCAN)
        paper_dems.append(dem_bytes(rasterize(canonical, paper_grid).heights))
        dems.append(rasterize(canonical, model.config.dem))
    latents = encode_dems(model, dems)
    wire_sizes = {b: wire_latents(latents, b)[0] for b in sweep}
    fitted = []
    for k, latent in enumerate(latents):
        try:
            message, fitted_bits = wire.encode_within(wire.KeyframeMessage("bandwidth", k, 0.0, latent), budget)
            fitted.append((len(message), fitted_bits))
        except wire.WireFormatError:
            fitted.append((None, None))
    fits = [f for f in fitted if f[0] is not None]
    per_keyframe = {
        "raw": float(np.mean(raw)),
        "range_image": float(np.mean(ranges)),
        "dem": float(np.mean([dem_bytes(d.heights) for d in dems])),
        "latent_fp32": float(latents[0].size * 4),
        "latent_wire": float(np.mean(wire_sizes[bits])),
    }
    report = {
        "sequence": str(sequence_dir),
        "config": {
            "model": model.config.name,
            "weights": weights,
            "bits": bits,
            "scans": int(scans),
            "dem": model.config.dem.to_dict(),
            "latent_shape": list(latents.shape[1:]),
            "range_image": {"rows": 64, "cols": 1024, "fov_deg": list(HDL64_FOV_DEG), "units": "cm uint16"},
            "zstd_level": ZSTD_LEVEL,
            "top_k": top_k,
            "exclusion": exclusion.describe(),
        },
        "n_scans": len(indices),
        "bytes": per_keyframe,
        "bytes_median": {
            "raw": float(np.median(raw)),
            "range_image": float(np.median(ranges)),
            "dem": float(np.median([dem_bytes(d.heights) for d in dems])),
            "latent_wire": float(np.median(wire_sizes[bits])),
        },
        "dem_paper_grid": float(np.mean(paper_dems)),
        "ratio_to_raw": {key: per_keyframe["raw"] / value for key, value in per_keyframe.items()},
        "wire_by_bits": {
            str(b): {"bytes": float(np.mean(wire_sizes[b])), "max_bytes": int(np.max(wire_sizes[b]))} for b in sweep
        },
        "within_budget": {
            "max_bytes": budget,
            "fits": len(fits),
            "of": len(fitted),
            "bytes_mean": float(np.mean([f[0] for f in fits])) if fits else None,
            "bits_mean": float(np.mean([f[1] for f in fits])) if fits else None,
            "bits_min": int(min(f[1] for f in fits)) if fits else None,
        },
        "ap_sequence": None,
        "ap_p1_float": None,
        "ap_p1_wire": None,
        "n_queries": 0,
        "n_revisits": 0,
    }
    ap_dir = ap_sequence if ap_sequence is not None else sequence_dir
    ap_seq = Sequence.open(ap_dir)
    if ap_seq.poses is None:
        return report
    ap_indices = list(range(0, len(ap_seq), max(1, ap_stride)))[:ap_max_frames]
    positions = ap_seq.positions[ap_indices]
    frame_ids = np.asarray(ap_seq.frame_ids)[ap_indices]
    allowed = exclusion.allowed(frame_ids, None if ap_seq.times is None else np.asarray(ap_seq.times)[ap_indices])
    if not np.any((ground_truth_distances(positions) < POSITIVE_M) & allowed):
        return report
    if ap_dir == sequence_dir and ap_indices == indices:
        ap_latents = latents
    else:
        ap_latents = _front_end(model, ap_seq, ap_indices, "encode (AP sequence)")[1]
    result = evaluate_top1(*best_matches(model, ap_latents, allowed, top_k, True, "P1 float"), positions, allowed)
    report.update(
        ap_sequence=str(ap_dir),
        ap_p1_float=float(result.p1.average_precision),
        n_queries=result.n_queries,
        n_revisits=result.n_revisits,
    )
    for b in sweep:
        ap = _ap(model, wire_latents(ap_latents, b)[1], positions, allowed, top_k, f"P1 {b}-bit")
        report["wire_by_bits"][str(b)]["ap_p1"] = ap
        if b == bits:
            report["ap_p1_wire"] = ap
    return report


def _kb(value) -> str:
    return f"{value / 1000:.1f}" if value is not None else "n/a"


def markdown_table(report: dict) -> str:
    """Table 6 (bytes per keyframe and per 100 scans, ratio to raw) plus the bits sweep."""
    b = report["bytes"]
    names = [
        ("raw", "raw point cloud (float32 x 4)"),
        ("range_image", "range image 64 x 1024, uint16 cm + zstd-19"),
        ("dem", f"DEM {report['config']['dem']['size']}^2 uint8 0.1 m + zstd-19"),
        ("latent_fp32", "latent, float32"),
        ("latent_wire", f"latent on the wire ({report['config']['bits']}-bit)"),
    ]
    lines = [
        f"Bandwidth on {report['sequence']} ({report['n_scans']} scans, model {report['config']['model']}, "
        f"latent {' x '.join(map(str, report['config']['latent_shape']))})",
        "",
        "| representation | kB / keyframe | kB / 100 scans | ratio to raw |",
        "|---|---:|---:|---:|",
    ]
    for key, label in names:
        lines.append(f"| {label} | {_kb(b[key])} | {b[key] * 100 / 1000:.0f} | {b['raw'] / b[key]:.0f}x |")
    lines.append(
        f"| DEM 500^2 x 0.1 m (seed grid) uint8 + zstd-19 | {_kb(report['dem_paper_grid'])} | "
        f"{report['dem_paper_grid'] * 100 / 1000:.0f} | {b['raw'] / report['dem_paper_grid']:.0f}x |"
    )
    fit = report["within_budget"]
    if fit["bits_mean"] is not None:
        lines.append(
            f"\nRate control to {fit['max_bytes']} bytes: {fit['fits']}/{fit['of']} keyframes fit, "
            f"{fit['bits_mean']:.1f} bits on average (min {fit['bits_min']}), {fit['bytes_mean']:.0f} bytes."
        )
    lines += ["", "| bits | bytes / keyframe (mean) | max | P1 AP | AP loss vs float |", "|---:|---:|---:|---:|---:|"]
    base = report.get("ap_p1_float")
    for bits, row in report["wire_by_bits"].items():
        ap = row.get("ap_p1")
        loss = f"{base - ap:+.3f}" if ap is not None and base is not None else "n/a"
        lines.append(
            f"| {bits} | {row['bytes']:.0f} | {row['max_bytes']} | {'n/a' if ap is None else f'{ap:.3f}'} | {loss} |"
        )
    if base is not None:
        lines.append(
            f"\nP1 AP float latent: {base:.3f} on {report['ap_sequence']} ({report['n_queries']} queries, "
            f"{report['n_revisits']} with a revisit < 4 m, {report['config']['exclusion']})."
        )
    else:
        lines.append("\nNo P1 AP: the AP sequence has no poses or no revisit outside the exclusion window.")
    return "\n".join(lines) + "\n"


__all__ = ["run_bandwidth", "markdown_table", "range_image", "dem_bytes", "wire_latents"]
