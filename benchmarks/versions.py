"""Query latency of two versions of the code, in lockstep: each query runs through one, then the other, in turn.

    python benchmarks/versions.py --trees OLD/src,NEW/src --store STORE.db [--model cpu|paper] [--queries 96]
                                  [--scans SEQ] [--precisions float32,bfloat16] [--verify 3,10]

On a shared machine the speed swings by a quarter over minutes, so two runs of ``query.py`` one after the other can
show any ratio; here both versions serve the same queries at the same moments, each in its own process (its own
``sys.path``: a git worktree's ``src``, say), against copies of the same store (a ``query.py --store-dir`` store).
Queries are the real scans of ``--scans`` perturbed by ``query.perturbed_scan`` (90 % of the points, 2 cm noise, a
random yaw). Printed: the per-stage medians of each version and the median per-query ratio NEW / OLD of each stage.
A "version" is a source tree, a difference-volume precision (``FinderNet.set_precision``) and a count of verified
candidates: ``--precisions float32,bfloat16`` without ``--trees`` compares the two precisions of this checkout's
code, ``--verify 3,10`` two verification depths.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

DEFAULT_SCANS = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"
SOURCE = str(Path(__file__).resolve().parents[1] / "src")


def serve(args) -> None:
    """The worker: answer query numbers from stdin with the detector's stage timings on stdout."""
    tree, precision, verify = args.worker.rsplit(",", 2)
    sys.path.insert(0, tree)  # before anything imports findernet
    from findernet.database import PlaceDatabase
    from findernet.detect import DetectionConfig, LoopDetector
    from findernet.io import Sequence
    from findernet.models import load_model
    from findernet.runtime import limit_threads
    from query import perturbed_scan

    limit_threads(1)
    scans = Sequence.open(args.scans)
    rng = np.random.default_rng(1)
    queries = [perturbed_scan(scans.scan(k), rng) for k in range(len(scans))]
    with tempfile.TemporaryDirectory() as scratch:
        store = Path(scratch) / "store.db"
        shutil.copy(args.store, store)
        with PlaceDatabase(store, create=False) as database:
            model = load_model(args.model)
            if precision != "float32":  # trees older than FinderNet.set_precision run float32 only
                model.set_precision(precision)
            config = DetectionConfig() if verify == "default" else DetectionConfig(verify=int(verify))
            detector = LoopDetector(model, database, config)
            detector.query(queries[0])  # warm-up
            print("ready", flush=True)
            for line in sys.stdin:
                detector.query(queries[int(line) % len(queries)])
                print(json.dumps(detector.timings.seconds), flush=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--trees",
        default=f"{SOURCE},{SOURCE}",
        help="OLD,NEW: the two source folders (each holding the findernet package; default: this checkout's, twice)",
    )
    parser.add_argument(
        "--precisions",
        default="float32,float32",
        help="OLD,NEW: their difference-volume precisions (float32 or bfloat16)",
    )
    parser.add_argument(
        "--verify",
        default="default,default",
        help="OLD,NEW: candidates each verifies (default: each tree's DetectionConfig default)",
    )
    parser.add_argument("--store", type=Path, help="a place database (e.g. one kept by query.py --store-dir)")
    parser.add_argument("--model", default="cpu", choices=["cpu", "paper"])
    parser.add_argument("--queries", type=int, default=96, help="queries through each version")
    parser.add_argument("--scans", type=Path, default=DEFAULT_SCANS, help="sequence whose scans are perturbed")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.worker:
        serve(args)
        return 0
    trees, precisions, verify = args.trees.split(","), args.precisions.split(","), args.verify.split(",")
    if len(trees) != 2 or len(precisions) != 2 or len(verify) != 2 or args.store is None or not args.store.is_file():
        parser.error("--trees OLD,NEW, --precisions OLD,NEW or --verify OLD,NEW, and an existing --store are required")
    if any(v != "default" and not (v.isdigit() and int(v) > 0) for v in verify):
        parser.error(f"--verify takes two positive counts (or 'default'), got {args.verify}")
    versions = [",".join(version) for version in zip(trees, precisions, verify, strict=True)]
    if versions[0] == versions[1]:
        parser.error("the two versions are the same: give two --trees, --precisions or --verify")
    command = [sys.executable, __file__, "--store", str(args.store), "--model", args.model, "--scans", str(args.scans)]
    workers = [
        subprocess.Popen([*command, "--worker", version], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        for version in versions
    ]
    for worker in workers:
        if worker.stdout.readline().strip() != "ready":
            parser.error("a worker did not start (see its error above)")
    stages = [{}, {}]
    for k in range(args.queries):
        for worker, seconds in zip(workers, stages, strict=True):
            worker.stdin.write(f"{k}\n")
            worker.stdin.flush()
            for stage, value in json.loads(worker.stdout.readline()).items():
                seconds.setdefault(stage, []).append(value * 1e3)
    for worker in workers:
        worker.stdin.close()
        worker.wait()
    print(f"{args.queries} queries, model {args.model}, store {args.store} ({os.path.getsize(args.store)} bytes)")
    print(f"{'stage':>14} {'old ms':>9} {'new ms':>9} {'new/old':>8}   (medians; ratio: median of per-query ratios)")
    for stage in dict.fromkeys([*stages[0], *stages[1]]):  # a stage one version lacks: blank there
        old, new = (np.array(seconds.get(stage, [np.nan] * args.queries)) for seconds in stages)
        ratio = np.median(new / np.maximum(old, 1e-9)) if np.isfinite(old).all() and np.isfinite(new).all() else np.nan
        print(f"{stage:>14} {np.median(old):9.1f} {np.median(new):9.1f} {ratio:8.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
