"""``findernet detect``: a sequence through the place database in order, its loops written as they are found.

loops.csv and best_matches.csv grow as scans are committed; report.json is written once the first scan is
in and again whatever ended the run, saying whether it completed, so an interrupted run continues with
``resume`` and ends as an uninterrupted one would.
"""

from __future__ import annotations

import csv
import logging
import math
from collections import Counter
from dataclasses import asdict
from functools import partial
from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, write_report
from findernet.canonical import levelling_summary
from findernet.config import SubmapConfig
from findernet.database import PlaceDatabase
from findernet.detect import STAGES, DetectionConfig, LoopDetector, SequenceRun, detect_sequence
from findernet.errors import DatabaseError
from findernet.eval.metrics import p1_summary
from findernet.io import Sequence

CSV_HEADER = ["query", "match", "distance", "yaw_deg", "fitness", "offset_m"]

log = logging.getLogger(__name__)


class _ResultFiles:
    """loops.csv and best_matches.csv of a run, kept up to date as its scans are committed (an ``on_scan``
    callback): the first call writes every row so far (a resumed run's included), later calls append."""

    def __init__(self, out: Path):
        self.out = out
        self.run: SequenceRun | None = None  # the run as of the last call
        self.written = 0  # entries of run.best already in the files

    def __call__(self, run: SequenceRun) -> None:
        mode = "a" if self.run is not None else "w"
        new = [m for m in run.best[self.written :] if m is not None]
        for name, matches, flag in (
            ("loops.csv", [m for m in new if m.is_loop], False),
            ("best_matches.csv", new, True),
        ):
            with open(self.out / name, mode, newline="") as handle:
                writer = csv.writer(handle)
                if mode == "w":
                    writer.writerow(CSV_HEADER + (["is_loop"] if flag else []))
                writer.writerows(
                    [
                        m.query_id,
                        m.candidate_id,
                        f"{m.distance:.6g}",
                        f"{m.yaw_deg:.3f}",
                        f"{m.fitness:.4f}",
                        f"{m.offset:.3f}",
                        *([int(m.is_loop)] if flag else []),
                    ]
                    for m in matches
                )
        self.run, self.written = run, len(run.best)


def read_loop_pairs(out) -> list[tuple[int, int]]:
    """The (query, match) frame ids of a run's loops.csv (none when the run wrote no loops)."""
    path = Path(out) / "loops.csv"
    if not path.is_file():
        return []
    with open(path, newline="") as handle:
        return [(int(row["query"]), int(row["match"])) for row in csv.DictReader(handle)]


def run(
    *,
    sequence: Path,
    out: Path,
    model,
    model_name: str,
    detection: DetectionConfig,
    exclusion: int = 50,
    db: Path | None = None,
    use_poses: bool = False,
    progress: bool = True,
    skip_invalid: bool = True,
    resume: bool = False,
    rerun: Path | None = None,
    use_gravity: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> RunResult:
    """Process ``sequence`` in order into the place database ``db`` (default OUT/places.db) and OUT's files;
    ``resume`` continues the database an interrupted run left (a fresh one when there is none)."""
    sequence = Sequence.open(sequence)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    db = Path(db) if db is not None else out / "places.db"
    if not resume and db.is_file() and db.stat().st_size > 0:
        raise DatabaseError(
            f"{db}: already exists; continue that run with --resume, or delete it or pass "
            "another --db to start a new one"
        )
    files = _ResultFiles(out)
    with PlaceDatabase(db) as database:
        detector = LoopDetector(model, database, detection)
        write = partial(
            _write_report,
            sequence=sequence,
            out=out,
            model_name=model_name,
            detection=detection,
            exclusion=exclusion,
            use_poses=use_poses,
            database=database,
            use_gravity=use_gravity,
            submap=submap,
        )

        def on_scan(run: SequenceRun) -> None:
            first = files.run is None
            files(run)
            if first:  # from now on report.json describes this run, complete or not
                write(run, error=None, completed=False)

        error = None
        try:
            detect_sequence(
                detector,
                sequence,
                exclusion,
                use_poses=use_poses,
                progress=progress,
                skip_invalid=skip_invalid,
                resume=resume,
                on_scan=on_scan,
                use_gravity=use_gravity,
                submap=submap,
            )
        except BaseException as exc:
            error = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            if files.run is not None:
                report = write(files.run, error=error, completed=error is None)
                if error is not None:
                    log.warning(
                        "%s: stopped after %d of %d scans (%s); results so far written, continue with --resume",
                        out,
                        len(files.run.frame_ids),
                        len(sequence),
                        error,
                    )
    result = RunResult(
        report, _summary(report, out), [out / "loops.csv", out / "best_matches.csv", out / "report.json"]
    )
    if rerun is not None:
        from findernet.viewer import log_detection

        recording = log_detection(sequence, read_loop_pairs(out), rerun, model.config.dem)
        result.lines.append(f"wrote {recording}")
        result.files.append(recording)
    return result


def _summary(report: dict, out: Path) -> list[str]:
    lines = []
    if report["resumed_scans"]:
        lines.append(f"resumed: {report['resumed_scans']} scans were already processed in {report['database']}")
    skipped = report["skipped"]
    if skipped["count"]:
        kinds = ", ".join(f"{n} {kind}" for kind, n in Counter(s["error"] for s in skipped["scans"]).most_common())
        lines.append(f"skipped {skipped['count']} of {report['n_scans']} scans ({kinds}); reasons in report.json")
    lines.append(
        f"{report['n_scans']} scans, {report['n_queries']} queries, {report['loops']} loops at distance <= "
        f"{report['threshold']:g}" + (f", {report['loops_correct']} within 4 m" if "loops_correct" in report else "")
    )
    timing = report["median_ms"]["total"]
    if timing is not None:
        lines.append(f"median query {timing:.1f} ms; {report['bytes_per_keyframe']:.0f} bytes per keyframe")
    lines.append(f"wrote {out}/loops.csv, best_matches.csv and report.json")
    return lines


def _write_report(
    run: SequenceRun,
    sequence,
    out: Path,
    model_name: str,
    detection: DetectionConfig,
    exclusion: int,
    use_poses: bool,
    database: PlaceDatabase,
    error: str | None,
    completed: bool,
    use_gravity: bool,
    submap: SubmapConfig,
) -> dict:
    """report.json of a (possibly partial) run; returns it."""
    storage = database.stats()
    timing_ms = {
        stage: float(np.median([t[stage] for t in run.timings]) * 1e3) if run.timings else None for stage in STAGES
    }
    report = {
        "sequence": str(sequence.root),
        "config": {
            "model": model_name,
            "detection": detection.to_dict(),
            "exclusion_frames": exclusion,
            "candidates": "pose-prior radius" if use_poses else _descriptor_candidates(detection),
            "levelling": levelling_summary(use_gravity and sequence.gravity is not None),
            "submap": submap.to_dict(),
        },
        "completed": completed,
        "error": error,
        "n_scans": len(sequence),
        "n_processed": len(run.frame_ids),
        "resumed_scans": run.resumed,
        "n_keyframes": len(database),
        "skipped": {"count": len(run.skipped), "scans": [asdict(s) for s in run.skipped]},
        "n_queries": len(run.timings),
        "loops": len(run.loops),
        "threshold": detection.threshold,
        "median_ms": timing_ms,
        "bytes_per_keyframe": storage["bytes_per_keyframe"],
        "file_bytes_per_keyframe": storage["file_bytes_per_keyframe"],
        "database": str(database.path),
    }
    if sequence.poses is not None:
        positions = sequence.positions
        index = {int(f): i for i, f in enumerate(sequence.frame_ids)}
        correct = [
            np.linalg.norm(positions[index[m.query_id]] - positions[index[m.candidate_id]]) < 4.0 for m in run.loops
        ]
        report["loops_correct"] = int(np.sum(correct))
        p1 = p1_summary(run, sequence, exclusion)
        report["n_revisits"] = p1.pop("n_revisits")
        report["p1"] = {key: value if math.isfinite(value) else None for key, value in p1.items()}
    write_report(out, report)
    return report


def _descriptor_candidates(detection: DetectionConfig) -> str:
    """How the candidates are found without pose priors, in words, for the report."""
    if detection.screen > detection.top_k:
        return (
            f"faiss {detection.screen} nearest global descriptors, the {detection.top_k} most alike by the DYT's "
            "coarse stage"
        )
    return "faiss top-k global descriptor"
