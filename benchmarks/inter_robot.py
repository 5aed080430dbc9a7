"""Latency and top-1 of the inter-robot detector settings against the single-robot ones, one database.

    python benchmarks/inter_robot.py --world W [--submap-scans 20 --submap-step 2 [--submap-centred]]
                                     [--distractors SEQ ...] [--queries 30] [--threads 1] [--out result.json]

W is a two-robot world (``findernet simulate --trajectory multi --robots 2 ... --out W``). Robot A's
keyframes go through the wire into a place database, as an agent receives them, with those of the
``--distractors`` sequences (other robots' maps elsewhere: never a true place), to measure against a larger
database (e.g. nine more robots' 300 keyframes each for 3,000); every k-th of robot B's
keyframes is a query (``--queries`` of them, evenly spaced), answered under each detector setting in
the same run: the single-robot defaults, the inter-robot settings of an earlier release (top 100,
verify 30, the learned distance), those of the release before the screen (all 300 candidates searched, 60
verified), the current ones with the learned distance re-ranking, screened on the search's own coarse grid
(before 2026-12-22's "fast" grid), and as they are (``INTER_ROBOT_DETECTION``: 300 screened to 60 by the DYT's coarse
stage on the "fast" grid, its correlation peak re-ranks, the best 30 verified). Printed per
setting: median ms per query with its stage split, the ratio to the single-robot median, and how many queries
with a ground-truth revisit (< 4 m) got a true place first.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from scipy.spatial.distance import cdist

from findernet.config import SubmapConfig
from findernet.database import PlaceDatabase
from findernet.detect import DetectionConfig, LoopDetector
from findernet.errors import FinderNetError
from findernet.eval.metrics import POSITIVE_M
from findernet.io import Sequence
from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION, get_model, make_wire_keyframes, to_database
from findernet.runtime import __version__, limit_threads

SETTINGS = {
    "single-robot": DetectionConfig(),
    "inter-robot, earlier (top 100, verify 30)": replace(
        INTER_ROBOT_DETECTION, top_k=100, screen=0, verify=30, rerank="distance"
    ),
    "inter-robot, unscreened (300, verify 60)": replace(INTER_ROBOT_DETECTION, top_k=300, screen=0, verify=60),
    "inter-robot, learned distance": replace(INTER_ROBOT_DETECTION, rerank="distance"),
    "inter-robot, search-grid screen": replace(INTER_ROBOT_DETECTION, screen_grid="search"),
    "inter-robot": INTER_ROBOT_DETECTION,
}


def robot_keyframes(model, folder: Path, robot: str, submap: SubmapConfig, indices=None):
    """A robot's keyframes as received over the wire, and the ground-truth positions of those kept."""
    sequence = Sequence.open(folder)
    poses = sequence.require_poses()
    indices = list(range(len(sequence))) if indices is None else indices
    keyframes, kept = make_wire_keyframes(model, sequence, indices, robot, submap=submap)
    return keyframes, poses[kept][:, :3, 3]


def main(argv=None) -> int:
    limit_threads()  # single-threaded BLAS/OpenMP: numpy was imported before findernet
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--world", type=Path, required=True, help="two-robot world with robot_a/ and robot_b/")
    parser.add_argument("--submap-scans", type=int, default=1, help="scans merged per keyframe (default 1)")
    parser.add_argument("--submap-step", type=int, default=1, help="scans between merged ones (default 1)")
    parser.add_argument(
        "--submap-centred", action="store_true", help="merge the scans around each keyframe's (findernet.submap)"
    )
    parser.add_argument(
        "--distractors",
        type=Path,
        nargs="*",
        default=[],
        help="more sequence folders whose keyframes join robot A's database (never a true place)",
    )
    parser.add_argument("--queries", type=int, default=30, help="robot B keyframes queried (default 30)")
    parser.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    parser.add_argument("--out", type=Path, default=None, help="also write the results as JSON")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    try:
        submap = SubmapConfig(args.submap_scans, args.submap_step, centred=args.submap_centred)
        model = get_model("cpu")
        database_keyframes, database_positions = robot_keyframes(model, args.world / "robot_a", "A", submap)
        n_b = len(Sequence.open(args.world / "robot_b"))
        picked = np.linspace(0, n_b - 1, min(args.queries, n_b)).round().astype(int).tolist()
        queries, query_positions = robot_keyframes(model, args.world / "robot_b", "B", submap, picked)
        distractors = [
            keyframe
            for k, folder in enumerate(args.distractors, 1)
            for keyframe in robot_keyframes(model, folder, f"D{k}", submap)[0]
        ]
    except FinderNetError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    gaps = cdist(query_positions, database_positions)
    revisit = gaps.min(axis=1) < POSITIVE_M
    results = {
        "world": str(args.world),
        "submap": submap.to_dict(),
        "threads": args.threads,
        "n_database": len(database_keyframes) + len(distractors),
        "distractors": [str(folder) for folder in args.distractors],
        "n_queries": len(queries),
        "n_revisits": int(revisit.sum()),
        "findernet_version": __version__,
        "settings": {},
    }
    print(
        f"inter-robot benchmark on {args.world}: database {len(database_keyframes)} keyframes of robot A and "
        f"{len(distractors)} of {len(args.distractors)} distractor sequence(s), "
        f"{len(queries)} queries of robot B ({int(revisit.sum())} with a revisit < {POSITIVE_M:g} m), "
        f"submap {submap.scans} x {submap.step}{' centred' * submap.centred}, {args.threads} thread(s)"
    )
    print(
        f"{'setting':<44}{'top_k':>6}{'verified':>9}{'median ms':>10}{'screen ms':>10}{'rerank ms':>10}"
        f"{'verify ms':>10}{'x single':>9}{'true first':>11}"
    )
    with tempfile.TemporaryDirectory() as folder:
        database = PlaceDatabase(Path(folder) / "a.sqlite")
        index_of = {}
        for position, keyframe in enumerate(database_keyframes):
            database.add(to_database(model, keyframe))
            index_of[keyframe.keyframe_id] = position
        first_free = max(index_of) + 1  # distractors' ids follow robot A's: never a true place
        database.add_many([replace(to_database(model, k), id=first_free + n) for n, k in enumerate(distractors)])
        base = None
        for name, config in SETTINGS.items():
            detector = LoopDetector(model, database, config)
            total, screen, rerank, verify, true_first = [], [], [], [], 0
            for k, query in enumerate(queries):
                keyframe = replace(to_database(model, query), id=-1)
                started = time.perf_counter()
                matches = detector.query(keyframe)
                total.append(time.perf_counter() - started)
                screen.append(detector.timings.seconds["screen"])
                rerank.append(detector.timings.seconds["rerank"])
                verify.append(detector.timings.seconds["verify"])
                first = index_of.get(matches[0].candidate_id) if matches else None
                if revisit[k] and first is not None and gaps[k, first] < POSITIVE_M:
                    true_first += 1
            median = float(np.median(total)) * 1e3
            base = base or median
            row = {
                "top_k": config.top_k,
                "screen": config.screen,
                "screen_grid": config.screen_grid,
                "verify": config.verify,
                "median_ms": median,
                "screen_ms": float(np.median(screen)) * 1e3,
                "rerank_ms": float(np.median(rerank)) * 1e3,
                "verify_ms": float(np.median(verify)) * 1e3,
                "ratio_to_single_robot": median / base,
                "true_first": true_first,
            }
            results["settings"][name] = row
            print(
                f"{name:<44}{config.top_k:>6}{config.verify:>9}{median:>10.0f}{row['screen_ms']:>10.0f}"
                f"{row['rerank_ms']:>10.0f}"
                f"{row['verify_ms']:>10.0f}{median / base:>8.1f}x{true_first:>7}/{int(revisit.sum())}"
            )
        database.close()
    if args.out:
        args.out.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
