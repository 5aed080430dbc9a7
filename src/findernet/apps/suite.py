"""``findernet eval suite``: the generalization yardstick, one row per evaluation set, one run.

Every set is data the shipped weights were never trained on and no setting was chosen on:
- ``nclt_keyframes`` (real, NCLT 2013-01-10: sparse voxel-filtered HDL-32E keyframes on a Segway, an
  opposite-direction revisit, SLAM-derived truth) and ``kitti00_head`` (real, front end only), read from
  a data folder (``../shared/data`` beside the checkout by default) and skipped when absent;
- the held-out simulated sets of ``findernet.eval.heldout`` (a sensor, sparse keyframes, lane changes,
  scene change, hills, a limited field of view that the training recipe never uses), generated on first use.

Per set it runs what the set supports: detection (P1 for FinderNet, the network alone, Scan Context as the
authors' code does it, levelled Scan Context, M2DP, and P2 for the hand-made descriptors; the candidate
stage's recall), the canonicalizer
experiment (+-60 deg), the DYT experiment and closure on ground-truth loop pairs. Each task writes its own
report under ``OUT/<set>/<task>/``; a rerun keeps finished tasks (delete one to redo it), so an interrupted
suite loses nothing. ``OUT/report.json`` and ``OUT/suite.md`` hold the table.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from findernet.apps.evaluation import run_closure, run_detection
from findernet.apps.experiments import run_canonicalizer, run_dyt
from findernet.apps.output import RunResult, write_report
from findernet.errors import ConfigError, FinderNetError
from findernet.eval.closure import closure_model
from findernet.eval.detection import json_safe
from findernet.eval.heldout import HELD_OUT_SETS, SMALL_SETS, materialise, median_points
from findernet.eval.methods import MethodOptions
from findernet.eval.metrics import Exclusion

DETECTION_METHODS = ("findernet", "findernet-network", "scancontext", "scancontext-levelled", "m2dp")
TASKS = ("detection", "canonicalizer", "dyt", "closure")


def default_data_root() -> Path:
    """``../shared/data`` beside the repository checkout this package runs from."""
    return Path(__file__).resolve().parents[4] / "shared" / "data"


@dataclass(frozen=True)
class SuiteSet:
    """One evaluation set: where it comes from and which tasks it supports."""

    name: str
    kind: str  # "real" | "held-out simulated"
    tasks: tuple[str, ...]
    description: str
    past_only: bool = False  # detection matches earlier scans only (an online robot's setting)

    def locate(self, data_root: Path, sim_root: Path, progress: bool) -> Path | None:
        """The set's sequence folder (generated first for a simulated set); None when a real set is absent."""
        if self.kind == "real":
            folder = data_root / self.name
            return folder if (folder / "velodyne").is_dir() else None
        return materialise(self.name, sim_root, workers=1, progress=progress)


REAL_SETS = (
    SuiteSet(
        "nclt_keyframes",
        "real",
        TASKS,
        "NCLT 2013-01-10, 400 voxel-filtered HDL-32E keyframes (2-5k points) on a Segway, opposite-direction "
        "revisit, SLAM + RTK truth",
        past_only=True,
    ),
    SuiteSet("kitti00_head", "real", ("canonicalizer",), "KITTI 00, 12 frames, HDL-64E (no loop: front end only)"),
)


def held_out_sets(small: bool) -> tuple[SuiteSet, ...]:
    """The held-out simulated sets of ``findernet.eval.heldout`` as suite sets: the tiny ones or the full ones."""
    sets = SMALL_SETS if small else HELD_OUT_SETS
    return tuple(
        SuiteSet(s.name, "held-out simulated", TASKS, f"{s.description} Holds out: {s.holds_out}.") for s in sets
    )


def suite_sets(small: bool = False) -> tuple[SuiteSet, ...]:
    """The full suite (real + every held-out set), or the small one (real + the tiny held-out sets)."""
    return REAL_SETS + held_out_sets(small)


def choose_sets(small: bool = False, names: str | None = None) -> tuple[SuiteSet, ...]:
    """The chosen suite, or the sets ``names`` lists (comma-separated, any suite's); FinderNetError on an
    unknown name."""
    if not names:
        return suite_sets(small)
    wanted = [name.strip() for name in names.split(",") if name.strip()]
    known = {s.name: s for s in REAL_SETS + held_out_sets(small=False) + held_out_sets(small=True)}
    unknown = sorted(set(wanted) - set(known))
    if unknown:
        raise FinderNetError(f"--sets: unknown {unknown}; known: {', '.join(sorted(known))}")
    return tuple(known[name] for name in wanted)


def _run_task(
    task: str, sequence: Path, out: Path, suite_set: SuiteSet, model: str, weights, pairs: int, progress: bool
) -> dict:
    """One task of one set, its report written under ``out``; returns the report."""
    if task == "detection":
        options = MethodOptions(model=model, weights=weights, max_p2_model_pairs=0)
        return run_detection(
            sequence=sequence,
            out=out,
            methods=",".join(DETECTION_METHODS),
            exclusion=Exclusion(past_only=suite_set.past_only),
            options=options,
            progress=progress,
        ).report
    if task == "canonicalizer":
        return run_canonicalizer(sequence, out=out, pairs=pairs, max_deg=60.0, progress=progress).report
    if task == "dyt":
        return run_dyt(sequence, out=out, model=model, weights=weights, pairs=pairs, progress=progress).report
    closure, grid = closure_model(model, weights=weights)
    return run_closure(
        sequence=sequence,
        out=out,
        model=closure,
        grid=grid,
        model_name=model,
        weights=weights,
        max_pairs=pairs,
        progress=progress,
    ).report


def _row(suite_set: SuiteSet, reports: dict) -> dict:
    """The table's columns for one set from its task reports (absent tasks leave their columns out)."""
    row = {"set": suite_set.name, "kind": suite_set.kind}
    detection = reports.get("detection")
    if detection:
        row["scans"], row["revisit_queries"] = detection["n_frames"], detection["n_revisits"]
        for name, metrics in detection["methods"].items():
            row[f"p1_ap/{name}"] = metrics["ap_p1"]
            row[f"p2_ap/{name}"] = metrics["ap_p2"]
        row["candidate_recall/findernet"] = detection["methods"]["findernet"]["candidate_recall"]
        row["candidate_recall/scancontext"] = detection["methods"]["scancontext"]["candidate_recall"]
        ranked = detection["methods"]["findernet"].get("descriptor_recall") or {}  # absent in older reports
        for k in (1, 10, 50):
            row[f"descriptor_recall@{k}/findernet"] = ranked.get(f"recall_at_{k}")
    canonical = reports.get("canonicalizer")
    if canonical:
        row["canonicalizer_fine_roll_deg"] = canonical["fine_roll_deg"]
        row["canonicalizer_fine_pitch_deg"] = canonical["fine_pitch_deg"]
        row["canonicalizer_over_5deg"] = canonical["fine_over_5deg"]
    dyt = reports.get("dyt")
    if dyt:
        revisit = dyt["variants"][dyt["default_variant"]]["revisit"]
        row["dyt_mean_deg"], row["dyt_p95_deg"] = revisit["mean_deg"], revisit["p95_deg"]
        row["dyt_flips"] = revisit["over_90deg"]
    closure = reports.get("closure")
    if closure:
        row["closure_success"] = closure["dem"]["success_rate"]
        row["closure_m"] = closure["dem"]["rte_m"]
        row["closure_deg"] = closure["dem"]["rre_deg"]
    return row


COLUMNS = (  # (report key, markdown header)
    ("scans", "scans"),
    ("points_per_scan", "points"),
    ("revisit_queries", "revisits"),
    ("p1_ap/findernet", "FinderNet"),
    ("p1_ap/findernet-network", "network alone"),
    ("p1_ap/scancontext", "Scan Context"),
    ("p1_ap/scancontext-levelled", "levelled SC"),
    ("p1_ap/m2dp", "M2DP"),
    ("descriptor_recall@1/findernet", "FinderNet recall@1"),
    ("descriptor_recall@10/findernet", "FinderNet recall@10"),
    ("descriptor_recall@50/findernet", "FinderNet recall@50"),
    ("candidate_recall/findernet", "FinderNet screened 10"),
    ("candidate_recall/scancontext", "SC recall@10"),
    ("canonicalizer_fine_roll_deg", "tilt roll °"),
    ("canonicalizer_fine_pitch_deg", "tilt pitch °"),
    ("canonicalizer_over_5deg", "tilt > 5°"),
    ("dyt_mean_deg", "DYT mean °"),
    ("dyt_p95_deg", "DYT p95 °"),
    ("dyt_flips", "DYT > 90°"),
    ("closure_success", "closure success"),
    ("closure_m", "closure m"),
    ("closure_deg", "closure °"),
)


def _cell(value) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"
    return str(value)


def markdown_table(rows: list[dict]) -> str:
    """P1 AP columns and the front end's errors, one row per set ('–': not measured on that set)."""
    header = "| set | kind | " + " | ".join(title for _, title in COLUMNS) + " |"
    lines = [header, "|" + "---|" * (len(COLUMNS) + 2)]
    for row in rows:
        lines.append(f"| {row['set']} | {row['kind']} | " + " | ".join(_cell(row.get(k)) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def run(
    *,
    out,
    sets: tuple[SuiteSet, ...] | None = None,
    data_root=None,
    sim_root=None,
    model: str = "cpu",
    weights=None,
    pairs: int = 100,
    progress: bool = True,
    log: Callable[[str], None] = print,
) -> RunResult:
    """Run every task of every set (keeping tasks a previous run finished); write report.json and suite.md.

    ``log`` gets a line as each task starts, fails or a set is skipped; the result's lines are the table, the
    failures and the skipped sets.
    """
    if pairs < 1:
        raise ConfigError(f"--pairs must be >= 1, got {pairs}")
    out_dir = Path(out)
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"--out {out_dir} exists and is not a folder")
    data_root = Path(data_root) if data_root is not None else default_data_root()
    sim_root = Path(sim_root) if sim_root is not None else out_dir / "sequences"
    sets = suite_sets() if sets is None else sets
    rows, skipped, failures, seconds = [], [], {}, {}
    for suite_set in sets:
        sequence = suite_set.locate(data_root, sim_root, progress)
        if sequence is None:
            skipped.append(suite_set.name)
            log(f"{suite_set.name}: not found under {data_root}, skipped")
            continue
        reports = {}
        for task in suite_set.tasks:
            task_dir = out_dir / suite_set.name / task
            done = task_dir / "report.json"
            if done.is_file():
                reports[task] = json.loads(done.read_text())
                continue
            log(f"{suite_set.name}: {task}")
            start = time.perf_counter()
            try:
                reports[task] = _run_task(task, sequence, task_dir, suite_set, model, weights, pairs, progress)
            except FinderNetError as exc:  # one task failing keeps the rest of the suite
                failures[f"{suite_set.name}/{task}"] = f"{type(exc).__name__}: {exc}"
                log(f"{suite_set.name}: {task} failed: {exc}")
            seconds[f"{suite_set.name}/{task}"] = time.perf_counter() - start
        row = _row(suite_set, reports)
        if suite_set.kind != "real":
            row["points_per_scan"] = median_points(sequence)
        rows.append({**row, "description": suite_set.description, "sequence": str(sequence)})
    report = json_safe(
        {
            "config": model,
            "weights": None if weights is None else str(weights),
            "pairs": pairs,
            "data_root": str(data_root),
            "detection_methods": list(DETECTION_METHODS),
            "rows": rows,
            "skipped_sets": skipped,
            "failures": failures,
            "seconds": seconds,
            "protocol": "P1/P2 as docs/evaluation.md (4 m, 50-frame exclusion; NCLT past-only); canonicalizer: random "
            "roll/pitch up to +-60 deg on pairs < 4 m; DYT: revisit pairs < 4 m, > 50 frames apart; "
            "closure: DEM stage on decoded DEMs, success < 2 m and < 5 deg",
        }
    )
    table = markdown_table(rows)
    report_path, table_path = write_report(out_dir, report), out_dir / "suite.md"
    table_path.write_text(table)
    lines = table.rstrip("\n").split("\n") + [f"failed: {name}: {reason}" for name, reason in failures.items()]
    if skipped:
        lines.append(f"skipped (not found under {data_root}): {', '.join(skipped)}")
    return RunResult(report, [*lines, f"wrote {out_dir}/report.json and suite.md"], [report_path, table_path])
