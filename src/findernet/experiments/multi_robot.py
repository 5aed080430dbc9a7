"""Multi-robot experiment (seed 7.5.3): robot A holds the database, robot B queries it, through the wire.

Both robots' scans (or submaps of several scans, ``findernet.submap``) go through the robot's own
front-end and then the wire format (quantized latent + canonicalization), so detection and closure only
ever see what a receiving robot would decode.
Detection: every query of B against all of A's keyframes (no temporal exclusion: different robots),
top-k by the global descriptor, re-ranked by the DYT's correlation peak (``rerank`` "dyt"; or by the learned
distance, "distance"), the best ``verify`` re-ordered by the registration of their decoded DEMs
(``INTER_ROBOT_DETECTION``, the agents' settings); P1 AP as in docs/evaluation.md.
Closure: on the decoded DEMs with the DYT's yaw and the decoder's offset undone (no raw clouds
cross between robots, so no ICP), for every query with a ground-truth revisit (its nearest database
scan, < 4 m) and for the detected true loops; errors against the shared-world ground truth, as the
seed's ATE / ARE.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial.distance import cdist
from tqdm import tqdm

from findernet.closure import ClosureConfig, close
from findernet.config import SubmapConfig
from findernet.detect import DetectionConfig
from findernet.errors import ClosureError, SequenceError
from findernet.eval.metrics import POSITIVE_M, RECALL_AT, descriptor_recall, evaluate_top1
from findernet.geometry import pose_error, relative_pose
from findernet.io import Sequence
from findernet.models import FinderNet, decode_latents
from findernet.multirobot import wire
from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION, make_wire_keyframes
from findernet.retrieval import best_matches, descriptors

SUCCESS_M, SUCCESS_DEG = 2.0, 5.0  # closure success of docs/evaluation.md
DISTRACTOR_OFFSET_M = 10_000.0  # between distractor maps, so that none lies within 4 m of another's place


def _close_pair(
    model,
    query: wire.KeyframeMessage,
    match: wire.KeyframeMessage,
    truth: np.ndarray,
    config: ClosureConfig,
    dyt_prior: bool,
) -> dict:
    """Closure of one pair on the decoded DEMs and its error against the ground truth."""
    yaw = None
    if dyt_prior:
        with torch.inference_mode():
            yaw = float(model.align(torch.from_numpy(query.latent)[None], torch.from_numpy(match.latent)[None])[0])
    query_dem, match_dem = decode_latents(model, np.stack([query.latent, match.latent]))
    try:
        closure = close(
            query,
            match,
            query_dem,
            match_dem,
            yaw_prior=yaw,
            config=config,
            resolution=model.config.dem.resolution,
            decoded=True,
            decoder_offset=model.config.decoder_offset,
        )
    except ClosureError as exc:
        return {"metres": float("inf"), "degrees": float("inf"), "accepted": False, "error": str(exc)}
    metres, degrees = pose_error(closure.T, truth)
    return {"metres": float(metres), "degrees": float(degrees), "accepted": bool(closure.accepted)}


def _summary(errors: list[dict]) -> dict:
    """Closure figures (docs/evaluation.md) over a list of pair errors."""
    if not errors:
        return {
            "n_pairs": 0,
            "success_rate": None,
            "rte_m": None,
            "rre_deg": None,
            "rte_all_m": None,
            "rre_all_deg": None,
        }
    metres = np.array([e["metres"] for e in errors])
    degrees = np.array([e["degrees"] for e in errors])
    success = (metres < SUCCESS_M) & (degrees < SUCCESS_DEG)
    finite = np.isfinite(metres)
    return {
        "n_pairs": len(errors),
        "success_rate": float(success.mean()),
        "rte_m": float(metres[success].mean()) if success.any() else None,
        "rre_deg": float(degrees[success].mean()) if success.any() else None,
        "rte_all_m": float(metres[finite].mean()) if finite.any() else None,
        "rre_all_deg": float(degrees[finite].mean()) if finite.any() else None,
        "n_failed": int((~finite).sum()),
    }


def run_multi_robot(
    database_dir,
    queries_dir,
    model: FinderNet,
    bits: int = wire.DEFAULT_BITS,
    detection: DetectionConfig = INTER_ROBOT_DETECTION,
    stride: int = 1,
    max_frames: int | None = None,
    closure: ClosureConfig | None = None,
    dyt_prior: bool = True,
    weights: str = "",
    submap: SubmapConfig = SubmapConfig(),
    distractors: tuple = (),
) -> dict:
    """Inter-robot P1 AP of B's queries against A's database, and closure errors; the report dict.

    ``distractors``: more sequence folders whose keyframes join A's database as places none of B's queries
    revisits (their positions moved DISTRACTOR_OFFSET_M apart), to measure the search against a larger map."""
    closure = closure or ClosureConfig(icp=False)
    robots = {}
    folders = [("A", database_dir), ("B", queries_dir)] + [(f"D{k}", d) for k, d in enumerate(distractors, 1)]
    for robot, folder in folders:
        sequence = Sequence.open(folder)
        poses = sequence.require_poses()
        indices = list(range(0, len(sequence), max(1, stride)))[:max_frames]
        keyframes, kept = make_wire_keyframes(model, sequence, indices, robot, bits, submap=submap)
        if not keyframes:
            raise SequenceError(f"{folder}: no usable scan (every one failed canonicalization)")
        robots[robot] = (keyframes, poses[kept], sum(len(wire.encode(k, bits)) for k in keyframes) / len(keyframes))
    (db, db_poses, db_bytes), (queries, query_poses, query_bytes) = robots["A"], robots["B"]
    n_own = len(db)
    for k in range(1, len(distractors) + 1):
        extra, extra_poses, _ = robots[f"D{k}"]
        extra_poses = extra_poses.copy()
        extra_poses[:, 0, 3] += k * DISTRACTOR_OFFSET_M
        db, db_poses = [*db, *extra], np.concatenate([db_poses, extra_poses])
    n_db, n_query = len(db), len(queries)
    latents = np.stack([k.latent for k in (*db, *queries)])
    positions = np.concatenate([db_poses[:, :3, 3], query_poses[:, :3, 3]])
    allowed = np.zeros((n_db + n_query, n_db + n_query), bool)
    allowed[n_db:, :n_db] = True
    seconds = []
    unit = descriptors(model, latents)
    best_index, best_distance = best_matches(
        model,
        latents,
        allowed,
        detection.top_k,
        progress=True,
        desc="inter-robot P1",
        verify=detection.verify,
        offset_weight=detection.offset_weight,
        seconds=seconds,
        unit=unit,
        rerank=detection.rerank,
        screen=detection.screen,
        screen_grid=detection.screen_grid,
    )
    result = evaluate_top1(best_index, best_distance, positions, allowed)
    ranked = descriptor_recall(unit, positions, allowed)

    gt = cdist(query_poses[:, :3, 3], db_poses[:, :3, 3])
    revisits = np.nonzero(gt.min(axis=1) < POSITIVE_M)[0]
    gt_errors = []
    for i in tqdm(revisits, desc="closure (ground-truth pairs)", unit="pair"):
        j = int(np.argmin(gt[i]))
        gt_errors.append(
            _close_pair(model, queries[i], db[j], relative_pose(query_poses[i], db_poses[j]), closure, dyt_prior)
        )
    detected_errors = []
    for i in range(n_query):
        j = int(best_index[n_db + i])
        if j >= 0 and gt[i, j] < POSITIVE_M:
            detected_errors.append(
                _close_pair(model, queries[i], db[j], relative_pose(query_poses[i], db_poses[j]), closure, dyt_prior)
            )
    on_gt = _summary(gt_errors)
    return {
        "sequence": {"database": str(database_dir), "queries": str(queries_dir)},
        "config": {
            "model": model.config.name,
            "weights": weights,
            "bits": bits,
            "top_k": detection.top_k,
            "screen": detection.screen,
            "screen_grid": detection.screen_grid,
            "verify": detection.verify,
            "rerank": detection.rerank,
            "offset_weight": detection.offset_weight,
            "submap": submap.to_dict(),
            "stride": stride,
            "max_frames": max_frames,
            "distractors": [str(d) for d in distractors],
            "dyt_prior": dyt_prior,
            "closure": closure.to_dict(),
            "protocol": "P1: each query of B against every keyframe of A, no exclusion; TP < 4 m",
        },
        "ap_p1": float(result.p1.average_precision),
        "max_f1_p1": float(result.p1.max_f1),
        "recall_at_1": float(result.recall_at_1),
        "descriptor_recall": ranked,
        "query_ms": {
            "median": 1000 * float(np.median(seconds)) if seconds else None,
            "p95": 1000 * float(np.percentile(seconds, 95)) if seconds else None,
            "what": "per query of B: descriptor candidates, learned re-ranking and DEM verification, one process",
        },
        "rte_m": on_gt["rte_m"],
        "rre_deg": on_gt["rre_deg"],
        "rte_all_m": on_gt["rte_all_m"],
        "rre_all_deg": on_gt["rre_all_deg"],
        "closure_success_rate": on_gt["success_rate"],
        "n_queries": n_query,
        "n_database": n_db,
        "n_database_own": n_own,
        "n_revisits": int(len(revisits)),
        "closure_ground_truth_pairs": on_gt,
        "closure_detected_loops": _summary(detected_errors),
        "bytes_per_keyframe": {"database": db_bytes, "queries": query_bytes},
    }


def _submap_words(report: dict) -> str:
    submap = report["config"]["submap"]
    if submap["scans"] == 1:
        return ""
    merged = f", merged with {submap['drift']:.1%} odometry drift" if submap["drift"] else ""
    return f"; keyframes of {submap['scans']} scans, {submap['step']} apart{merged}"


def markdown_summary(report: dict) -> str:
    gt, det = report["closure_ground_truth_pairs"], report["closure_detected_loops"]

    def num(value, fmt=".3f"):
        return "n/a" if value is None else format(value, fmt)

    return (
        "\n".join(
            [
                f"Multi-robot: database {report['sequence']['database']} ({report['n_database']} keyframes), queries "
                f"{report['sequence']['queries']} ({report['n_queries']}, {report['n_revisits']} with a revisit "
                "< 4 m); "
                f"model {report['config']['model']}, {report['config']['bits']}-bit wire latents "
                f"({report['bytes_per_keyframe']['queries']:.0f} B per keyframe){_submap_words(report)}",
                "",
                "| metric | value |",
                "|---|---:|",
                f"| P1 AP | {num(report['ap_p1'])} |",
                f"| max F1 (P1) | {num(report['max_f1_p1'])} |",
                f"| Recall@1 | {num(report['recall_at_1'])} |",
                "| descriptor candidate recall@1 / @10 / @50 | "
                + " / ".join(num(report["descriptor_recall"][f"recall_at_{k}"]) for k in RECALL_AT)
                + " |",
                f"| search per query, median / p95 | {num(report['query_ms']['median'], '.1f')} / "
                f"{num(report['query_ms']['p95'], '.1f')} ms |",
                f"| closure, ground-truth pairs: mean error (all) | {num(gt['rte_all_m'], '.2f')} m / "
                f"{num(gt['rre_all_deg'], '.2f')} deg |",
                f"| closure, ground-truth pairs: success rate (< 2 m, < 5 deg) | {num(gt['success_rate'])} |",
                f"| closure, ground-truth pairs: mean error (successful) | {num(gt['rte_m'], '.2f')} m / "
                f"{num(gt['rre_deg'], '.2f')} deg |",
                f"| closure, detected true loops: success rate | {num(det['success_rate'])} ({det['n_pairs']} loops) |",
            ]
        )
        + "\n"
    )
