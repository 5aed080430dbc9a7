"""Query latency of the two-stage loop detector versus database size, and two-stage vs exhaustive.

    python benchmarks/query.py [--config cpu|paper] [--weights W] [--sizes 100,1000,4500] [--queries 20]
                               [--scans SEQ] [--sequence SEQ --stride 3] [--threads 1] [--out result.json]

What it measures, all in one run so that the ratios are meaningful on a noisy machine:
- per-query latency breakdown (canonicalise, DEM, encode, candidate search, re-rank, total) for real
  scans (perturbed: 90 % of the points, 2 cm noise, random yaw) against databases of each size;
- the databases hold the real keyframes of ``--scans`` plus perturbed copies of their latents (random
  yaw rotation, noise, gain; descriptors recomputed from the perturbed latents) to reach each size --
  the output says how many of each;
- exhaustive re-ranking (every keyframe through the network) at the sizes up to ``--exhaustive-max``,
  and its per-candidate cost extrapolated to the larger sizes;
- with ``--sequence``: P1 AP of two-stage vs exhaustive detection on that sequence (same latents);
- bytes per keyframe in the store.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
import time
from pathlib import Path

import faiss
import numpy as np
import torch

from findernet import __version__, limit_threads
from findernet.database import Keyframe, PlaceDatabase
from findernet.detect import STAGES, DetectionConfig, LoopDetector, detect_sequence, p1_summary
from findernet.errors import CheckpointError, FinderNetError
from findernet.geometry import rpy_matrix, se3, transform_points
from findernet.io import Sequence
from findernet.models import FinderNet, ModelConfig, load_model
from findernet.models.dyt import rotate

DEFAULT_SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"


def build_model(args) -> tuple[FinderNet, str]:
    """The shipped (or given) weights; a seeded random model when none ship yet (said in the output)."""
    try:
        return load_model(args.config, weights=args.weights), str(args.weights or "shipped")
    except CheckpointError as exc:
        if args.weights is not None:
            raise
        torch.manual_seed(0)
        print(f"note: no shipped weights ({exc}); timing a randomly initialised model (seed 0)")
        return FinderNet(ModelConfig.named(args.config)).eval(), "random-init"


def perturbed_scan(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A re-observation: 90 % of the points, 2 cm noise, a random yaw of the sensor."""
    keep = points[rng.permutation(len(points))[: int(0.9 * len(points))]].copy()
    keep[:, :3] += rng.normal(scale=0.02, size=(len(keep), 3)).astype(np.float32)
    return transform_points(se3(rpy_matrix(0.0, 0.0, rng.uniform(-np.pi, np.pi))), keep)


def filler_keyframes(model, real: list[Keyframe], count: int, first_id: int, rng, batch: int = 64):
    """``count`` perturbed copies of the real keyframes' latents (descriptors recomputed from them),
    yielded as (keyframe, index of the real keyframe copied)."""
    latents = torch.from_numpy(np.stack([k.latent for k in real]))
    noise = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    made = 0
    with torch.inference_mode():
        while made < count:
            n = min(batch, count - made)
            source = rng.integers(0, len(real), n)
            yaw = torch.from_numpy(rng.uniform(-np.pi, np.pi, n)).float()
            gain = torch.from_numpy(rng.uniform(0.9, 1.1, (n, 1, 1, 1))).float()
            copies = rotate(latents[source], yaw) * gain
            copies = torch.relu(copies + 0.05 * copies.std() * torch.randn(copies.shape, generator=noise))
            descriptors = model.global_descriptor(copies).numpy()
            for j in range(n):
                original = real[source[j]]
                yield Keyframe(id=first_id + made + j, latent=copies[j].numpy(), descriptor=descriptors[j],
                               roll_deg=original.roll_deg, pitch_deg=original.pitch_deg, plane=original.plane,
                               sensor_height=original.sensor_height, source=f"copy of {original.source}"), source[j]
            made += n


def summarise(timings: list[dict]) -> dict:
    return {stage: {"median_ms": float(np.median([t[stage] for t in timings]) * 1e3),
                    "p90_ms": float(np.percentile([t[stage] for t in timings], 90) * 1e3)} for stage in STAGES}


def print_table(title: str, rows: dict) -> None:
    print(f"\n{title}")
    print(f"{'keyframes':>10} " + " ".join(f"{s:>13}" for s in STAGES) + "   (median ms)")
    for size, stages in rows.items():
        same = (f"   same place: top-1 {stages['top1_same_place']:.0%}, in candidates "
                f"{stages['candidates_same_place']:.0%}" if "top1_same_place" in stages else "")
        print(f"{size:>10} " + " ".join(f"{stages[s]['median_ms']:>13.1f}" for s in STAGES) + same)


def latency_vs_size(args, model, workdir: Path) -> dict:
    """One database per size (nested: the same keyframes, cut at each size); every query runs against
    every size in turn, so machine-load swings hit all sizes alike."""
    scans = Sequence.open(args.scans)
    rng = np.random.default_rng(args.seed)
    config = DetectionConfig(top_k=args.top_k)
    sizes = sorted(args.sizes)
    databases = [PlaceDatabase(workdir / f"bench_{size}.db") for size in sizes]
    detectors = [LoopDetector(model, database, config) for database in databases]
    real = [detectors[0].make_keyframe(path, k, source=str(path)) for k, path in enumerate(scans.scan_paths)]
    fill = filler_keyframes(model, real, max(sizes) - len(real), len(real), rng)
    stream = [(keyframe, k) for k, keyframe in enumerate(real)] + list(fill)
    origin = [int(source) for _, source in stream]  # keyframe id -> the real keyframe it shows
    add_seconds = []
    for keyframe, _ in stream:
        for size, detector in zip(sizes, detectors, strict=True):
            if len(detector.database) < size:
                started = time.perf_counter()
                detector.add(keyframe)
                add_seconds.append(time.perf_counter() - started)
    queries = [perturbed_scan(scans.scan(k % len(scans)), rng) for k in range(args.queries)]
    detectors[0].query(queries[0])  # warm-up (allocations, thread pools)
    timings = {size: [] for size in sizes}
    top1_same = dict.fromkeys(sizes, 0)
    candidates_same = dict.fromkeys(sizes, 0)
    exhaustive = {size: [] for size in sizes if size <= args.exhaustive_max}
    for k, points in enumerate(queries):
        place = k % len(real)
        for size, detector in zip(sizes, detectors, strict=True):
            matches = detector.query(points)
            timings[size].append(dict(detector.timings.seconds))
            top1_same[size] += bool(matches) and origin[matches[0].candidate_id] == place
            candidates_same[size] += any(origin[m.candidate_id] == place for m in matches)
            if size in exhaustive and k < args.exhaustive_queries:
                detector.query(points, exhaustive=True)
                exhaustive[size].append(dict(detector.timings.seconds))
    results = {}
    for size in sizes:
        results[size] = summarise(timings[size])
        results[size]["top1_same_place"] = top1_same[size] / len(queries)
        results[size]["candidates_same_place"] = candidates_same[size] / len(queries)
    stats = databases[-1].stats()
    for database in databases:
        database.close()
    return {"real_keyframes": len(real), "sizes": results, "storage": stats,
            "exhaustive": {size: summarise(t) for size, t in exhaustive.items() if t},
            "add_ms_median": float(np.median(add_seconds) * 1e3)}


def sequence_ap(args, model, workdir: Path) -> dict:
    """P1 of two-stage and exhaustive detection on the same sequence (latents computed once).

    Every ``--stride``-th scan of the first ``--max-scans`` is used; the exclusion window of
    ``--exclusion`` frames becomes ceil(exclusion / stride) scans of that subsequence."""
    full = Sequence.open(args.sequence)
    full.require_poses()
    keep = np.arange(0, min(len(full), args.max_scans or len(full)), args.stride)
    sequence = Sequence(full.root, full.frame_ids[keep], [full.scan_paths[k] for k in keep], full.poses[keep],
                        None if full.times is None else full.times[keep], full.tr)
    exclusion = math.ceil(args.exclusion / args.stride)
    with PlaceDatabase(workdir / "front.db") as scratch:
        front = LoopDetector(model, scratch)
        keyframes = [front.make_keyframe(p, int(f), source=str(p))
                     for f, p in zip(sequence.frame_ids, sequence.scan_paths, strict=True)]
    out = {}
    for mode in ("two_stage", "exhaustive"):
        with PlaceDatabase(workdir / f"{mode}.db") as database:
            detector = LoopDetector(model, database, DetectionConfig(top_k=args.top_k))
            started = time.perf_counter()
            run = detect_sequence(detector, sequence, exclusion, exhaustive=mode == "exhaustive",
                                  keyframes=keyframes, progress=True)
            out[mode] = {**p1_summary(run, sequence, exclusion), "seconds": time.perf_counter() - started}
    out["ap_difference"] = out["two_stage"]["ap_p1"] - out["exhaustive"]["ap_p1"]
    out.update(n_scans=len(sequence), stride=args.stride, exclusion_scans=exclusion)
    return out


def main(argv=None) -> int:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument("--scans", type=Path, default=DEFAULT_SCANS, help="KITTI-layout folder of real scans")
    parser.add_argument("--sizes", type=lambda s: [int(v) for v in s.split(",")], default=[100, 1000, 4500])
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument("--exhaustive-max", type=int, default=100, help="largest size re-ranked exhaustively")
    parser.add_argument("--exhaustive-queries", type=int, default=3)
    parser.add_argument("--sequence", type=Path, default=None, help="sequence with poses for the AP comparison")
    parser.add_argument("--max-scans", type=int, default=0, help="only the first scans of --sequence (0 = all)")
    parser.add_argument("--stride", type=int, default=1, help="use every STRIDE-th scan of --sequence")
    parser.add_argument("--exclusion", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=None,
                        help="torch CPU threads (default: torch's choice); 1 avoids oversubscription on a busy machine")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
        faiss.omp_set_num_threads(args.threads)
    try:
        model, weights = build_model(args)
        print(f"findernet {__version__}, config {args.config}, weights {weights}, torch threads "
              f"{torch.get_num_threads()}, top-k {args.top_k}")
        with tempfile.TemporaryDirectory() as workdir:
            result = latency_vs_size(args, model, Path(workdir))
            ap = sequence_ap(args, model, Path(workdir)) if args.sequence else None
    except FinderNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sizes = result["sizes"]
    n_real = result["real_keyframes"]
    print(f"\ndatabases: {n_real} real keyframes from {args.scans} + perturbed copies of their latents "
          f"(random yaw, noise, gain) up to {max(sizes)} keyframes; queries: {args.queries} perturbed real scans; "
          "'same place' = the query's own source scan or a copy of it")
    print_table("two-stage (FAISS top-k + re-rank)", sizes)
    if result["exhaustive"]:
        print_table("exhaustive re-ranking", result["exhaustive"])
    small, large = min(sizes), max(sizes)
    total = {s: sizes[s]["total"]["median_ms"] for s in sizes}
    print(f"\nflatness: median total at {large} / at {small} keyframes = {total[large] / total[small]:.2f}x; "
          f"candidate search {sizes[large]['candidates']['median_ms']:.2f} ms vs "
          f"{sizes[small]['candidates']['median_ms']:.2f} ms")
    for size, stages in result["exhaustive"].items():
        print(f"exhaustive / two-stage at {size}: {stages['total']['median_ms'] / total[size]:.1f}x "
              f"({stages['rerank']['median_ms']:.0f} vs {sizes[size]['rerank']['median_ms']:.0f} ms re-rank)")
    if result["exhaustive"]:
        size = max(result["exhaustive"])
        per_candidate = result["exhaustive"][size]["rerank"]["median_ms"] / size
        for big in (s for s in sizes if s > size):
            print(f"exhaustive at {big} (extrapolated from {per_candidate:.1f} ms per candidate): "
                  f"~{per_candidate * big / 1e3:.1f} s per query, ~{per_candidate * big / total[big]:.0f}x two-stage")
    target = "met" if total[large] <= 100 else "NOT met"
    print(f"target <= 100 ms median end to end at {large} keyframes ({args.config}): {total[large]:.1f} ms, {target}")
    storage = result["storage"]
    print(f"storage: {storage['bytes_per_keyframe']:.0f} bytes per keyframe in records "
          f"({storage['latent_bytes_per_keyframe']:.0f} latent), {storage['file_bytes_per_keyframe']:.0f} "
          f"bytes per keyframe on disk; durable add {result['add_ms_median']:.2f} ms median")
    if ap is not None:
        print(f"\nAP on {args.sequence} ({ap['n_scans']} scans, stride {args.stride}, exclusion "
              f"{ap['exclusion_scans']} scans): two-stage "
              f"{ap['two_stage']['ap_p1']:.4f} vs exhaustive {ap['exhaustive']['ap_p1']:.4f} "
              f"(difference {ap['ap_difference']:+.4f}); {ap['two_stage']['n_revisits']} revisit queries; "
              f"time {ap['two_stage']['seconds']:.0f} s vs {ap['exhaustive']['seconds']:.0f} s")
        result["sequence_ap"] = ap
    if args.out:
        result.update({"config": args.config, "weights": weights, "findernet_version": __version__,
                       "queries": args.queries, "top_k": args.top_k})
        args.out.write_text(json.dumps(result, indent=2, default=str))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
