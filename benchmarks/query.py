"""Query latency and index-stage recall of the loop detector versus database size, against the exact index.

    python benchmarks/query.py [--model cpu|paper] [--weights W] [--precision float32|bfloat16]
                               [--sizes 100,10000,100000] [--queries 20]
                               [--recall-queries 500] [--scans SEQ] [--sequence SEQ --stride 3] [--threads 1]
                               [--seed 0] [--store-dir DIR] [--out result.json]

What it measures, all in one run so that the ratios are meaningful on a noisy machine:
- per-query latency breakdown (canonicalize, DEM, encode, candidate search, re-rank, verify, total) for real
  scans (perturbed: 90 % of the points, 2 cm noise, random yaw) against databases of each size, with the
  index ``IndexConfig`` picks for that size (flat, then an inverted file) and with the exact flat index (the
  baseline);
  the front-end runs once per query, its time is added to every size's total;
- the databases hold the real keyframes of ``--scans`` plus perturbed copies of their latents (random
  yaw rotation, noise, gain; descriptors recomputed from the perturbed latents) to reach each size, built
  with ``PlaceDatabase.add_many`` -- the output says how many of each; ``--store-dir`` keeps them for later runs
  (10^6 keyframes took 43 minutes to generate on a busy 2-core machine);
- index-stage recall: the chosen index's nearest (as deep as the detector searches, ``DetectionConfig.depth``)
  among the exact search's, for the queries (real scans) and ``--recall-queries`` more perturbed latents, overall
  and for each kind;
- memory: resident and peak memory of a fresh process serving each store, FAISS index bytes, the store's bytes
  per keyframe (latent, descriptor, the rest) in records and on disk;
- open time: a first open (store checked, index built from its descriptors and saved beside it) in that fresh
  process, then a reopen that loads the saved index;
- exhaustive re-ranking (every keyframe through the network) at the sizes up to ``--exhaustive-max``,
  and its per-candidate cost extrapolated to the larger sizes;
- with ``--sequence``: P1 AP of two-stage vs exhaustive detection on that sequence (same latents).
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import math
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict, replace
from pathlib import Path

import faiss
import numpy as np
import torch

from findernet.database import PlaceDatabase, PlaceRecord, derived_path
from findernet.detect import (
    FRONT_END,
    INDEX_FILE,
    STAGES,
    DetectionConfig,
    LoopDetector,
    detect_sequence,
)
from findernet.errors import CheckpointError, FinderNetError
from findernet.eval.metrics import p1_summary
from findernet.geometry import rpy_matrix, se3, transform_points
from findernet.io import Sequence
from findernet.models import FinderNet, ModelConfig, load_model, weights_path
from findernet.models.dyt import rotate
from findernet.runtime import __version__, limit_threads

DEFAULT_SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"


def build_model(args) -> tuple[FinderNet, str]:
    """The shipped (or given) weights; a seeded random model when none ship yet (said in the output)."""
    try:
        return load_model(args.model, weights=args.weights, precision=args.precision), str(args.weights or "shipped")
    except CheckpointError as exc:
        if args.weights is not None:
            raise
        torch.manual_seed(0)
        print(f"note: no shipped weights ({exc}); timing a randomly initialized model (seed 0)")
        return FinderNet(ModelConfig.named(args.model)).eval().set_precision(args.precision), "random-init"


def perturbed_scan(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A re-observation: 90 % of the points, 2 cm noise, a random yaw of the sensor."""
    keep = points[rng.permutation(len(points))[: int(0.9 * len(points))]].copy()
    keep[:, :3] += rng.normal(scale=0.02, size=(len(keep), 3)).astype(np.float32)
    return transform_points(se3(rpy_matrix(0.0, 0.0, rng.uniform(-np.pi, np.pi))), keep)


def filler_keyframes(model, real: list[PlaceRecord], count: int, first_id: int, rng, batch: int = 64):
    """``count`` perturbed copies of the real keyframes' latents (descriptors recomputed from them),
    yielded as (keyframe, index of the real keyframe copied); made in whole batches, so that a longer stream
    starts with a shorter one's keyframes."""
    latents = torch.from_numpy(np.stack([k.latent for k in real]))
    noise = torch.Generator().manual_seed(int(rng.integers(1 << 31)))
    made = 0
    with torch.inference_mode():
        while made < count:
            source = rng.integers(0, len(real), batch)
            yaw = torch.from_numpy(rng.uniform(-np.pi, np.pi, batch)).float()
            gain = torch.from_numpy(rng.uniform(0.9, 1.1, (batch, 1, 1, 1))).float()
            copies = rotate(latents[source], yaw) * gain
            copies = torch.relu(copies + 0.05 * copies.std() * torch.randn(copies.shape, generator=noise))
            descriptors = model.global_descriptor(copies).numpy()
            for j in range(min(batch, count - made)):
                original = real[source[j]]
                yield (
                    PlaceRecord(
                        id=first_id + made + j,
                        latent=copies[j].numpy(),
                        descriptor=descriptors[j],
                        roll_deg=original.roll_deg,
                        pitch_deg=original.pitch_deg,
                        plane=original.plane,
                        sensor_height=original.sensor_height,
                        source=f"copy of {original.source}",
                    ),
                    source[j],
                )
            made += batch


def summarize(timings: list[dict]) -> dict:
    return {
        stage: {
            "median_ms": float(np.median([t[stage] for t in timings]) * 1e3),
            "p90_ms": float(np.percentile([t[stage] for t in timings], 90) * 1e3),
        }
        for stage in STAGES
    }


def print_table(title: str, rows: dict) -> None:
    print(f"\n{title}")
    print(f"{'keyframes':>10} " + " ".join(f"{s:>13}" for s in STAGES) + "   (median ms)")
    for size, stages in rows.items():
        same = f"   same place top-1 {stages['top1_same_place']:.0%}" if "top1_same_place" in stages else ""
        print(f"{size:>10} " + " ".join(f"{stages[s]['median_ms']:>13.1f}" for s in STAGES) + same)


def memory_bytes(field: str = "VmRSS") -> int:
    """This process's resident set size (VmRSS) or its peak (VmHWM)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(f"{field}:"):
            return int(line.split()[1]) * 1024
    raise RuntimeError(f"no {field} in /proc/self/status")


def serve_memory(args, model) -> dict:
    """Resident memory of this (fresh) process once it has opened the ``--serve`` store, built (and saved) its
    index and answered one query -- what a robot serving that map holds -- and the open and index times."""
    with_model = memory_bytes()
    started = time.perf_counter()
    with PlaceDatabase(args.serve, create=False) as database:
        opened = time.perf_counter()
        detector = LoopDetector(model, database, DetectionConfig(top_k=args.top_k))
        indexed = time.perf_counter()
        detector.query(perturbed_scan(Sequence.open(args.scans).scan(0), np.random.default_rng(args.seed)))
        return {
            "rss_bytes": memory_bytes(),
            "peak_bytes": memory_bytes("VmHWM"),
            "model_rss_bytes": with_model,
            "open_s": opened - started,
            "index_s": indexed - opened,
            "index_loaded": detector.index_loaded,
        }


def measure_serving(args, path: Path) -> dict:
    """``serve_memory`` of a store, in a fresh process (so the benchmark's own allocations do not count), after
    removing any index saved beside it (so that this open builds one)."""
    derived_path(path, INDEX_FILE).unlink(missing_ok=True)
    command = [
        sys.executable,
        __file__,
        "--serve",
        str(path),
        "--model",
        args.model,
        "--scans",
        str(args.scans),
        "--top-k",
        str(args.top_k),
        "--seed",
        str(args.seed),
    ] + (["--weights", str(args.weights)] if args.weights else [])
    done = subprocess.run(command, capture_output=True, text=True, check=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def index_bytes(index) -> int:
    """Bytes a FAISS index holds: the float32 vectors, plus an inverted file's ids and cell centroids."""
    held = index.ntotal * index.d * 4
    if isinstance(index, faiss.IndexIVF):
        held += index.ntotal * 8 + index.nlist * index.d * 4
    return held


def build_stores(
    model, real: list[PlaceRecord], sizes: list[int], store_dir: Path, rng, key: dict
) -> tuple[list[Path], np.ndarray]:
    """Nested stores (one keyframe stream, cut at each size), written in bulk transactions; returns their paths
    and, per keyframe id, the real keyframe it shows.  Each store is closed and marked complete (a JSON beside
    it naming ``key`` and its size) as soon as it is full; a run whose stores are all marked reuses them."""
    paths = [store_dir / f"bench_seed{key['seed']}_{size}.db" for size in sizes]
    marks = [path.with_suffix(".json") for path in paths]
    origin_path = store_dir / f"bench_seed{key['seed']}_{max(sizes)}_origin.npy"
    if (
        all(
            mark.is_file() and json.loads(mark.read_text()) == {**key, "size": size}
            for mark, size in zip(marks, sizes, strict=True)
        )
        and origin_path.is_file()
    ):
        print(f"reusing the stores in {store_dir} (seed {key['seed']})")
        return paths, np.load(origin_path)
    for path, mark in zip(paths, marks, strict=True):
        for stale in (mark, path, Path(f"{path}-wal"), Path(f"{path}-shm"), derived_path(path, INDEX_FILE)):
            stale.unlink(missing_ok=True)
    origin = np.empty(max(sizes), dtype=np.int64)
    stream = itertools.chain(
        ((k, j) for j, k in enumerate(real)), filler_keyframes(model, real, max(sizes) - len(real), len(real), rng)
    )
    open_stores = dict(zip(sizes, (PlaceDatabase(path) for path in paths), strict=True))
    started, done = time.perf_counter(), 0
    while chunk := list(itertools.islice(stream, 4096)):
        origin[[k.id for k, _ in chunk]] = [source for _, source in chunk]
        done += len(chunk)
        for size, database in list(open_stores.items()):
            database.add_many([k for k, _ in chunk[: max(0, size - len(database))]])
            if len(database) == size:
                database.close()
                np.save(store_dir / f"bench_seed{key['seed']}_{size}_origin.npy", origin[:size])
                marks[sizes.index(size)].write_text(json.dumps({**key, "size": size}))
                del open_stores[size]
        if done % (25 * 4096) < 4096:
            print(
                f"  stores: {done} of {max(sizes)} keyframes, {done / (time.perf_counter() - started):.0f} a second",
                flush=True,
            )
    return paths, origin


def prepared_stores(args, model, real: list[PlaceRecord], store_dir: Path) -> tuple[list[Path], np.ndarray]:
    """``build_stores`` for this run's seed, sizes, scans and model (their own random stream, so that reused
    stores meet the same queries)."""
    weights = Path(args.weights) if args.weights else weights_path(args.model)
    digest = hashlib.sha256(weights.read_bytes()).hexdigest()[:16]  # new weights, new latents: rebuild the stores
    key = {"seed": args.seed, "scans": str(args.scans), "config": args.model, "weights": digest}
    return build_stores(model, real, sorted(args.sizes), store_dir, np.random.default_rng([args.seed, 0]), key)


def latency_vs_size(args, model, workdir: Path, store_dir: Path) -> dict:
    """Per size, the chosen index and the exact one over the same store; every query runs against every size
    in turn, so machine-load swings hit all sizes alike."""
    scans = Sequence.open(args.scans)
    rng = np.random.default_rng([args.seed, 1])  # queries, probes, timed adds: the same whether stores are reused
    config = DetectionConfig(top_k=args.top_k)
    exact_config = replace(
        config, index=replace(config.index, flat_max=max(config.index.flat_max, 2 * max(args.sizes)))
    )
    sizes = sorted(args.sizes)
    with PlaceDatabase(workdir / "front.db") as scratch:
        front = LoopDetector(model, scratch, config)
        real = [front.make_keyframe(path, k, source=str(path)) for k, path in enumerate(scans.scan_paths)]
        started = time.perf_counter()
        paths, origin = prepared_stores(args, model, real, store_dir)
        build_seconds = time.perf_counter() - started
        runs = {}
        for size, path in zip(sizes, paths, strict=True):
            serving = measure_serving(args, path)
            started = time.perf_counter()
            database = PlaceDatabase(path, create=False)
            opened = time.perf_counter()
            detector = LoopDetector(model, database, config)
            runs[size] = {
                "database": database,
                "open_s": opened - started,
                "index_s": time.perf_counter() - opened,
                "index_loaded": detector.index_loaded,
                "serving": serving,
                "modes": {"chosen": detector, "exact": LoopDetector(model, database, exact_config)},
                "timings": {"chosen": [], "exact": []},
                "top1": {"chosen": 0, "exact": 0},
                "exhaustive": [],
            }
            print(
                f"  {size} keyframes: first open {serving['open_s'] + serving['index_s']:.1f} s, "
                f"{serving['rss_bytes'] / 2**20:.0f} MiB resident ({serving['peak_bytes'] / 2**20:.0f} peak); "
                f"reopen {runs[size]['open_s'] + runs[size]['index_s']:.1f} s",
                flush=True,
            )
        queries = [perturbed_scan(scans.scan(k % len(scans)), rng) for k in range(args.queries)]
        front.make_keyframe(queries[0], -1)  # warm-up (allocations, thread pools)
        for k, points in enumerate(queries):
            keyframe = front.make_keyframe(points, -1)
            front_seconds = {stage: front.timings.seconds[stage] for stage in FRONT_END}
            for size, run in runs.items():
                for mode, detector in run["modes"].items():
                    matches = detector.query(keyframe)
                    seconds = {**detector.timings.seconds, **front_seconds}
                    seconds["total"] += sum(front_seconds.values())
                    run["timings"][mode].append(seconds)
                    best = matches[0].candidate_id if matches else size  # past size: an earlier run's timed add
                    run["top1"][mode] += best < size and origin[best] == k % len(real)
                if len(run["database"]) <= args.exhaustive_max and k < args.exhaustive_queries:
                    run["modes"]["chosen"].query(keyframe, exhaustive=True)
                    run["exhaustive"].append(dict(run["modes"]["chosen"].timings.seconds))
        probes = [keyframe.descriptor for keyframe, _ in filler_keyframes(model, real, args.recall_queries, 0, rng)]
        probes += [front.make_keyframe(points, -1).descriptor for points in queries]
    results, exhaustive = {}, {}
    scans_from = len(probes) - len(queries)  # probes[scans_from:] are the real-scan queries
    for size, run in runs.items():
        (detector, exact), database = run["modes"].values(), run["database"]
        recall, tie_recall, index_seconds, exact_seconds = [], [], [], []
        for descriptor in probes:
            started = time.perf_counter()
            found, scores = detector.nearest_descriptors(descriptor, size)
            middle = time.perf_counter()
            truth, exact_scores = exact.nearest_descriptors(descriptor, size)
            index_seconds.append(middle - started)
            exact_seconds.append(time.perf_counter() - middle)
            recall.append(len(set(found) & set(truth)) / len(truth))
            tie_recall.append(np.count_nonzero(scores >= exact_scores[-1] - TIE) / len(truth))
        sweep = nprobe_sweep(detector.index, exact, probes, size, args.probe_sweep, config.depth)
        index_type, held = type(detector.index).__name__, index_bytes(detector.index)  # what the queries used
        adds = []  # they grow the store: ids after its last, so that a reused store takes them too
        for keyframe, _ in filler_keyframes(model, real, 10, int(database.ids.max()) + 1, rng):
            started = time.perf_counter()
            detector.add(keyframe)
            adds.append(time.perf_counter() - started)
        storage = database.stats()
        results[size] = {
            "index": index_type,
            "index_config": asdict(config.index),
            **summarize(run["timings"]["chosen"]),
            "exact": {
                "index": type(exact.index).__name__,
                **summarize(run["timings"]["exact"]),
                "top1_same_place": run["top1"]["exact"] / len(queries),
                "index_stage_ms_median": float(np.median(exact_seconds) * 1e3),
            },
            "top1_same_place": run["top1"]["chosen"] / len(queries),
            "index_stage_ms_median": float(np.median(index_seconds) * 1e3),
            "index_recall": float(np.mean(recall)),
            "index_recall_ties": float(np.mean(tie_recall)),
            "index_recall_latents": float(np.mean(recall[:scans_from])),
            "index_recall_scans": float(np.mean(recall[scans_from:])),
            "recall_queries": len(probes),
            "nprobe_sweep": sweep,
            "open_s": run["open_s"],
            "index_s": run["index_s"],
            "index_loaded": run["index_loaded"],
            "serving": run["serving"],
            "index_bytes": held,
            "storage": storage,
            "durable_add_ms_median": float(np.median(adds) * 1e3),
        }
        if run["exhaustive"]:
            exhaustive[size] = summarize(run["exhaustive"])
        database.close()
    return {"real_keyframes": len(real), "sizes": results, "exhaustive": exhaustive, "build_s": build_seconds}


TIE = 1e-5  # cosine similarities this close to the exact k-th one are a tie: either keyframe is a correct answer


def nprobe_sweep(index, exact: LoopDetector, probes, size: int, values, k: int) -> dict:
    """Top-k recall against the exact search and median search ms of an inverted file at other nprobe values
    (the whole store eligible); empty for a flat index."""
    if not isinstance(index, faiss.IndexIVF) or not values:
        return {}
    rows = np.stack([np.asarray(d, np.float32).ravel() for d in probes])
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    truth = [exact.nearest_descriptors(d, size) for d in probes]
    sweep = {}
    for nprobe in values:
        params, seconds, hits, tie_hits = faiss.SearchParametersIVF(nprobe=min(nprobe, index.nlist)), [], 0, 0
        for row, (expected, expected_scores) in zip(rows, truth, strict=True):
            started = time.perf_counter()
            scores, found = index.search(row[None], k, params=params)
            seconds.append(time.perf_counter() - started)
            hits += len(set(found[0].tolist()) & set(expected.tolist()))
            tie_hits += np.count_nonzero(scores[0] >= expected_scores[-1] - TIE)
        sweep[nprobe] = {
            "recall": hits / (k * len(rows)),
            "recall_ties": tie_hits / (k * len(rows)),
            "search_ms_median": float(np.median(seconds) * 1e3),
        }
    return sweep


def sequence_ap(args, model, workdir: Path) -> dict:
    """P1 of two-stage and exhaustive detection on the same sequence (latents computed once).

    Every ``--stride``-th scan of the first ``--max-scans`` is used; the exclusion window of
    ``--exclusion`` frames becomes ceil(exclusion / stride) scans of that subsequence."""
    full = Sequence.open(args.sequence)
    full.require_poses()
    keep = np.arange(0, min(len(full), args.max_scans or len(full)), args.stride)
    sequence = Sequence(
        full.root,
        full.frame_ids[keep],
        [full.scan_paths[k] for k in keep],
        full.poses[keep],
        None if full.times is None else full.times[keep],
        full.tr,
    )
    exclusion = math.ceil(args.exclusion / args.stride)
    with PlaceDatabase(workdir / "front.db") as scratch:
        front = LoopDetector(model, scratch)
        keyframes = [
            front.make_keyframe(p, int(f), source=str(p))
            for f, p in zip(sequence.frame_ids, sequence.scan_paths, strict=True)
        ]
    out = {}
    for mode in ("two_stage", "exhaustive"):
        with PlaceDatabase(workdir / f"{mode}.db") as database:
            detector = LoopDetector(model, database, DetectionConfig(top_k=args.top_k))
            started = time.perf_counter()
            run = detect_sequence(
                detector, sequence, exclusion, exhaustive=mode == "exhaustive", keyframes=keyframes, progress=True
            )
            out[mode] = {**p1_summary(run, sequence, exclusion), "seconds": time.perf_counter() - started}
    out["ap_difference"] = out["two_stage"]["ap_p1"] - out["exhaustive"]["ap_p1"]
    out.update(n_scans=len(sequence), stride=args.stride, exclusion_scans=exclusion)
    return out


def main(argv=None) -> int:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", choices=["cpu", "paper"], default="cpu")
    parser.add_argument("--weights", type=Path, default=None)
    parser.add_argument(
        "--precision",
        choices=["float32", "bfloat16"],
        default="float32",
        help="the difference-volume CNN's arithmetic (FinderNet.set_precision)",
    )
    parser.add_argument("--scans", type=Path, default=DEFAULT_SCANS, help="KITTI-layout folder of real scans")
    parser.add_argument("--sizes", type=lambda s: [int(v) for v in s.split(",")], default=[100, 10000, 100000])
    parser.add_argument("--queries", type=int, default=20)
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument(
        "--recall-queries",
        type=int,
        default=500,
        help="perturbed latents whose index-stage top-k is compared with the exact search's",
    )
    parser.add_argument(
        "--probe-sweep",
        type=lambda s: [int(v) for v in s.split(",") if v],
        default=[8, 16, 32, 64],
        help="nprobe values whose recall and search time are also measured on inverted-file sizes",
    )
    parser.add_argument("--exhaustive-max", type=int, default=100, help="largest size re-ranked exhaustively")
    parser.add_argument("--exhaustive-queries", type=int, default=3)
    parser.add_argument("--sequence", type=Path, default=None, help="sequence with poses for the AP comparison")
    parser.add_argument("--max-scans", type=int, default=0, help="only the first scans of --sequence (0 = all)")
    parser.add_argument("--stride", type=int, default=1, help="use every STRIDE-th scan of --sequence")
    parser.add_argument("--exclusion", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads",
        type=int,
        default=None,
        help="torch CPU threads (default: torch's choice); 1 avoids oversubscription on a busy machine",
    )
    parser.add_argument(
        "--serve",
        type=Path,
        default=None,
        help="internal: print the resident memory of a process serving this store (JSON), then exit",
    )
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument(
        "--store-dir",
        type=Path,
        default=None,
        help="keep the generated stores here and reuse them on a later run with the same seed, "
        "sizes, scans and model (each run's 10 timed adds stay in them; default: a temporary "
        "folder)",
    )
    args = parser.parse_args(argv)
    torch.manual_seed(args.seed)
    if args.threads:
        torch.set_num_threads(args.threads)
        faiss.omp_set_num_threads(args.threads)
    try:
        model, weights = build_model(args)
        if args.serve:
            print(json.dumps(serve_memory(args, model)))
            return 0
        print(
            f"findernet {__version__}, config {args.model}, weights {weights}, precision {args.precision}, "
            f"torch threads {torch.get_num_threads()}, top-k {args.top_k}"
        )
        with tempfile.TemporaryDirectory() as workdir:
            result = latency_vs_size(args, model, Path(workdir), args.store_dir or Path(workdir))
            ap = sequence_ap(args, model, Path(workdir)) if args.sequence else None
    except FinderNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    sizes = result["sizes"]
    n_real = result["real_keyframes"]
    print(
        f"\ndatabases: {n_real} real keyframes from {args.scans} + perturbed copies of their latents "
        f"(random yaw, noise, gain) up to {max(sizes)} keyframes; queries: {args.queries} perturbed real scans; "
        "'same place' = the query's own source scan or a copy of it"
    )
    print_table("two-stage, index chosen by size (IndexConfig)", sizes)
    print_table("two-stage, exact flat index (baseline)", {size: row["exact"] for size, row in sizes.items()})
    if result["exhaustive"]:
        print_table("exhaustive re-ranking", result["exhaustive"])
    print(
        f"\nindex policy {sizes[max(sizes)]['index_config']}; stores built in {result['build_s']:.0f} s (bulk add_many)"
    )
    print(
        f"{'keyframes':>10} {'index':>14} {'query ms':>9} {'exact ms':>9} {'index ms':>9} {'exact':>7} "
        f"{'recall':>7} {'latents':>7} {'scans':>7} {'build s':>7} {'reopen s':>8} {'RSS MiB':>8} {'peak MiB':>8} "
        f"{'RAM B/kf':>9} {'index B/kf':>10} {'record B/kf':>11} {'latent':>7} {'disk B/kf':>9} {'add ms':>7}"
    )
    for size, row in sizes.items():
        storage, serving = row["storage"], row["serving"]
        print(
            f"{size:>10} {row['index']:>14} {row['total']['median_ms']:>9.1f} "
            f"{row['exact']['total']['median_ms']:>9.1f} {row['index_stage_ms_median']:>9.2f} "
            f"{row['exact']['index_stage_ms_median']:>7.2f} {row['index_recall']:>7.4f} "
            f"{row['index_recall_latents']:>7.4f} {row['index_recall_scans']:>7.4f} "
            f"{serving['open_s'] + serving['index_s']:>7.1f} {row['open_s'] + row['index_s']:>8.1f} "
            f"{serving['rss_bytes'] / 2**20:>8.0f} {serving['peak_bytes'] / 2**20:>8.0f} "
            f"{(serving['rss_bytes'] - serving['model_rss_bytes']) / size:>9.0f} "
            f"{row['index_bytes'] / size:>10.0f} "
            f"{storage['bytes_per_keyframe']:>11.0f} {storage['latent_bytes_per_keyframe']:>7.0f} "
            f"{storage['file_bytes_per_keyframe']:>9.0f} {row['durable_add_ms_median']:>7.2f}"
        )
    print(
        "query/exact ms: median end to end (front-end once per query); index/exact: median index-stage ms; "
        f"recall: top-{DetectionConfig(top_k=args.top_k).depth} of the chosen index among the exact search's (the "
        "depth the detector searches before screening), over "
        f"{sizes[max(sizes)]['recall_queries']} queries (latents: the perturbed latents, scans: the {args.queries} "
        "real-scan queries); build s: first open in a fresh process (store checked, index built from its "
        "descriptors and saved); reopen s: the next open, loading the saved index; RSS / peak: that fresh process "
        "once it loaded the model, opened the store, built its index and answered a query; RAM B/kf: its growth "
        "from the model-only RSS, per keyframe; "
        "record B/kf: stored latent + descriptor + metadata; add ms: durable single add incl. index"
    )
    for size, row in sizes.items():
        serving = row["serving"]
        print(
            f"open at {size}: store {serving['open_s']:.1f} s + index built {serving['index_s']:.1f} s; reopened"
            f": store {row['open_s']:.1f} s + index {row['index_s']:.1f} s "
            f"({row['index_loaded']} keyframes from the saved index)"
        )
        for nprobe, point in row["nprobe_sweep"].items():
            print(
                f"inverted file at {size}, nprobe {nprobe}: recall {point['recall']:.4f} (ties counted "
                f"{point['recall_ties']:.4f}), search {point['search_ms_median']:.2f} ms"
            )
    total = {s: sizes[s]["total"]["median_ms"] for s in sizes}
    for size, stages in result["exhaustive"].items():
        print(
            f"exhaustive / two-stage at {size}: {stages['total']['median_ms'] / total[size]:.1f}x "
            f"({stages['rerank']['median_ms']:.0f} vs {sizes[size]['rerank']['median_ms']:.0f} ms re-rank)"
        )
    if result["exhaustive"]:
        size = max(result["exhaustive"])
        per_candidate = result["exhaustive"][size]["rerank"]["median_ms"] / size
        for big in (s for s in sizes if s > size):
            print(
                f"exhaustive at {big} (extrapolated from {per_candidate:.1f} ms per candidate): "
                f"~{per_candidate * big / 1e3:.1f} s per query, ~{per_candidate * big / total[big]:.0f}x two-stage"
            )
    for size, limit in ((100_000, 100.0), (1_000_000, 150.0)):
        if size in sizes:
            row = sizes[size]
            print(
                f"targets at {size}: median {total[size]:.1f} ms (<= {limit:.0f}: "
                f"{'met' if total[size] <= limit else 'NOT met'}), index recall {row['index_recall']:.4f} "
                f"(>= 0.99: {'met' if row['index_recall'] >= 0.99 else 'NOT met'}; counting a found keyframe as "
                f"good as the exact k-th as a hit: {row['index_recall_ties']:.4f})"
            )
    if ap is not None:
        print(
            f"\nAP on {args.sequence} ({ap['n_scans']} scans, stride {args.stride}, exclusion "
            f"{ap['exclusion_scans']} scans): two-stage "
            f"{ap['two_stage']['ap_p1']:.4f} vs exhaustive {ap['exhaustive']['ap_p1']:.4f} "
            f"(difference {ap['ap_difference']:+.4f}); {ap['two_stage']['n_revisits']} revisit queries; "
            f"time {ap['two_stage']['seconds']:.0f} s vs {ap['exhaustive']['seconds']:.0f} s"
        )
        result["sequence_ap"] = ap
    if args.out:
        result.update(
            {
                "config": args.model,
                "weights": weights,
                "precision": args.precision,
                "findernet_version": __version__,
                "queries": args.queries,
                "top_k": args.top_k,
            }
        )
        args.out.write_text(json.dumps(result, indent=2, default=str))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
