"""``findernet detect``: loops of a sequence against its own place database."""

from __future__ import annotations

import argparse
from pathlib import Path

from findernet.cli.options import (
    COUNT,
    METRES,
    NON_NEGATIVE,
    add_config_options,
    add_device,
    add_gravity,
    add_model,
    add_out,
    add_precision,
    add_rerun,
    add_sequence,
    add_submap,
    config_from_options,
    number,
    submap_config,
)
from findernet.detect import DetectionConfig

DETECTION_OPTIONS = {
    "threshold": "re-ranking distance (the learned distance less half the DYT's correlation peak) at or below which "
    f"the best match is a loop (default {DetectionConfig().threshold:g}: the shipped cpu weights' P1 precision 0.99 "
    "on simulated calibration sets)",
    "top_k": f"FAISS candidates re-ranked per query (default {DetectionConfig().top_k})",
    "screen": "FAISS candidates screened by the DYT's coarse stage, of which the best --top-k are re-ranked "
    f"(default {DetectionConfig().screen}, about 0.5 ms each; 0 = the descriptor's top-k as they are)",
    "verify": "best re-ranked candidates verified by registering their decoded DEMs; a loop must pass (default "
    f"{DetectionConfig().verify}, about 2.3 ms each; 0 = the network's distance alone)",
    "radius": "pose-prior search radius in m (default 15)",
}


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "detect",
        help="find loops in a sequence: query each scan against the older ones, then store it",
        description="Process a KITTI-layout sequence in order. Each scan is canonicalized, rasterized and "
        "encoded, queried against the stored keyframes outside the exclusion window (FAISS on the global "
        "descriptor screened by the DYT's coarse stage to the top --top-k, or the pose-prior radius with "
        "--use-poses; then DYT + Difference-CNN re-ranking, "
        "then DEM-registration verification of the best --verify), and added to the place database together with "
        "what it found. loops.csv (query, match, distance, yaw_deg, fitness) and best_matches.csv grow as scans "
        "are processed; report.json says whether the run completed and which scans were skipped. An interrupted "
        "run continues with --resume and ends as an uninterrupted one would.",
    )
    add_sequence(p)
    add_out(p)
    add_model(p)
    add_precision(p)
    add_config_options(
        p,
        DetectionConfig,
        DETECTION_OPTIONS,
        types={"threshold": number(), "top_k": COUNT, "screen": NON_NEGATIVE, "verify": NON_NEGATIVE, "radius": METRES},
    )
    p.add_argument(
        "--exclusion",
        type=NON_NEGATIVE,
        default=50,
        help="the most recent scans a query may not match (default 50 frames)",
    )
    p.add_argument(
        "--use-poses",
        action="store_true",
        help="use the sequence's poses as pose priors (radius search) instead of FAISS",
    )
    p.add_argument(
        "--db",
        type=Path,
        default=None,
        help="place database to create, or to continue with --resume (default OUT/places.db)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run that left the place database (same model and detection options "
        "required); the scans it stored are not processed again",
    )
    p.add_argument(
        "--skip-invalid",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="skip scans that cannot be read or levelled, listed in report.json (default); "
        "--no-skip-invalid stops at the first one",
    )
    add_gravity(p)
    add_submap(p)
    add_device(p)
    add_rerun(p)
    p.set_defaults(func=_run_detect)


def _run_detect(args):
    from findernet.apps import detect
    from findernet.models import load_model

    model = load_model(args.model, device=args.device, weights=args.weights, precision=args.precision)
    result = detect.run(
        sequence=args.sequence,
        out=args.out,
        model=model,
        model_name=args.model,
        detection=config_from_options(DetectionConfig, args, DETECTION_OPTIONS),
        exclusion=args.exclusion,
        db=args.db,
        use_poses=args.use_poses,
        skip_invalid=args.skip_invalid,
        resume=args.resume,
        rerun=args.rerun,
        use_gravity=args.gravity,
        submap=submap_config(args),
    )
    print(result.summary())
