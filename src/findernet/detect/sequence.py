"""A sequence through a LoopDetector in order: each scan queried against the older ones, then stored.

``detect_sequence`` stores each scan's keyframe together with what its query found (a database note, one
transaction), and a scan it skips as a note alone, so a run killed at any point resumes from its last
commit and ends with the results of an uninterrupted run.
"""

from __future__ import annotations

import bisect
import hashlib
import json
import logging
import math
from dataclasses import asdict, dataclass, field

from findernet.config import SubmapConfig
from findernet.database import PlaceDatabase
from findernet.detect.config import FRONT_END, Match
from findernet.detect.detector import LoopDetector
from findernet.errors import (
    DatabaseError,
    InvalidScanError,
    NoGroundPlaneError,
    ScanReadError,
)
from findernet.odometry import merge_poses
from findernet.submap import submap_scan

SKIPPABLE = (ScanReadError, InvalidScanError, NoGroundPlaneError)  # a scan that cannot be read or levelled
SETTINGS_KEY = "detect_settings"  # database metadata: what a run's results depend on besides the scans

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SkippedScan:
    """A scan ``detect_sequence`` left out because it could not be read or levelled: no keyframe, no query."""

    frame: int
    file: str
    error: str  # the exception's type name
    reason: str


@dataclass
class SequenceRun:
    """What ``detect_sequence`` found, per processed scan in sequence order: its frame id and best match
    (None: no query, no candidate, or skipped), the per-query stage timings and the skipped scans; the first
    ``resumed`` scans came from the database's notes."""

    frame_ids: list = field(default_factory=list)
    best: list = field(default_factory=list)
    timings: list = field(default_factory=list)
    skipped: list = field(default_factory=list)
    resumed: int = 0

    @property
    def loops(self) -> list[Match]:
        return [m for m in self.best if m is not None and m.is_loop]

    def record(
        self, frame: int, match: Match | None = None, seconds: dict | None = None, skipped: SkippedScan | None = None
    ) -> None:
        """Append one processed scan."""
        self.frame_ids.append(int(frame))
        self.best.append(match)
        if seconds is not None:
            self.timings.append(seconds)
        if skipped is not None:
            self.skipped.append(skipped)


def _note(match: Match | None = None, seconds: dict | None = None, skipped: SkippedScan | None = None) -> dict:
    """The database note of one processed scan, from which ``_from_note`` rebuilds its ``record`` call."""
    if skipped is not None:
        return {"skipped": {k: v for k, v in asdict(skipped).items() if k != "frame"}}
    return {"match": None if match is None else asdict(match), "seconds": seconds}


def _from_note(frame: int, note: dict) -> dict:
    if "skipped" in note:
        return {"skipped": SkippedScan(frame, **note["skipped"])}
    return {"match": None if note["match"] is None else Match(**note["match"]), "seconds": note["seconds"]}


def detection_settings(
    detector: LoopDetector,
    exclusion: int,
    use_poses: bool,
    exhaustive: bool,
    use_gravity: bool = False,
    submap: SubmapConfig = SubmapConfig(),
) -> dict:
    """Everything a run's matches depend on besides the scans (JSON types): a resumed run must agree."""
    digest = hashlib.sha256()
    for key, value in sorted(detector.model.state_dict().items()):
        digest.update(key.encode())
        digest.update(value.detach().cpu().contiguous().numpy().tobytes())
    settings = {
        "model": detector.model.config.to_dict(),
        "weights_sha256": digest.hexdigest(),
        "detection": detector.config.to_dict(),
        "canonical": detector.canonical_config.to_dict(),
        "registration": detector.registration_config.to_dict(),
        "exclusion_frames": int(exclusion),
        "use_poses": bool(use_poses),
        "exhaustive": bool(exhaustive),
    }
    # only when used: a run without them resumes with settings written before they existed
    if use_gravity:
        settings["use_gravity"] = True
    if detector.model.precision != "float32":
        settings["precision"] = detector.model.precision
    if submap != SubmapConfig():
        settings["submap"] = {k: v for k, v in submap.to_dict().items() if k != "centred" or v}
    return json.loads(json.dumps(settings))


def _differences(old, new, prefix: str = "") -> list[str]:
    """'key: old -> new' for every leaf where two JSON trees differ."""
    if isinstance(old, dict) and isinstance(new, dict):
        return [
            line
            for key in sorted(set(old) | set(new), key=str)
            for line in _differences(old.get(key), new.get(key), f"{prefix}{key}.")
        ]
    return [] if old == new else [f"{prefix.rstrip('.')}: {old} -> {new}"]


def _check_settings(database: PlaceDatabase, settings: dict, resume: bool) -> None:
    """Record the run's settings in the database, or on resuming check that they are those it was built with."""
    stored = database.meta.get(SETTINGS_KEY)
    if resume and stored is not None:
        changed = _differences(json.loads(stored), settings)
        if changed:
            raise DatabaseError(
                f"{database.path}: built with other settings than this run's ({'; '.join(changed)}); "
                "resume with the model and detection options it was made with, or start a new "
                "database"
            )
        return
    if resume and len(database):
        raise DatabaseError(
            f"{database.path}: holds {len(database)} keyframes but no detect settings (not made by "
            "'findernet detect', or by a version that could not resume); it cannot be resumed"
        )
    database.set_meta({SETTINGS_KEY: json.dumps(settings, sort_keys=True)})


def _resumed_run(database: PlaceDatabase, frame_ids: list[int]) -> SequenceRun:
    """The processed first scans of a sequence as the database's notes hold them (what a resumed run continues)."""
    notes = database.notes()
    done = 0
    while done < len(frame_ids) and frame_ids[done] in notes:
        done += 1
    stray = sorted(set(notes) - set(frame_ids[:done]))
    if stray:
        raise DatabaseError(
            f"{database.path}: holds results of frames {stray[:10]} that are not among this "
            f"sequence's first {done} scans: made from another sequence, or scans were renamed"
        )
    run = SequenceRun(resumed=done)
    for frame in frame_ids[:done]:
        run.record(frame, **_from_note(frame, notes[frame]))
    skipped = {s.frame for s in run.skipped}
    if database.ids.tolist() != [f for f in run.frame_ids if f not in skipped]:
        raise DatabaseError(f"{database.path}: its keyframes and its per-scan results disagree; it cannot be resumed")
    return run


def detect_sequence(
    detector: LoopDetector,
    sequence,
    exclusion: int = 50,
    use_poses: bool = False,
    exhaustive: bool = False,
    progress: bool = True,
    keyframes=None,
    skip_invalid: bool = False,
    resume: bool = False,
    on_scan=None,
    use_gravity: bool = True,
    submap: SubmapConfig = SubmapConfig(),
) -> SequenceRun:
    """Process a sequence in order: query each scan against the stored keyframes of scans more than
    ``exclusion`` frames (positions in the sequence) older, then store it with what it found.

    ``keyframes`` (one per scan) skips the front-end, e.g. to replay the same latents with another search
    mode.  ``skip_invalid``: a scan that cannot be read or levelled is recorded as skipped (no keyframe;
    still a frame of the window, so skips do not shift which scans the others may match) instead of raising.
    ``resume``: continue the run the database holds (its settings must match), so that the result is that of
    an uninterrupted run.  ``on_scan(run)`` is called after each scan is committed, and once at the start.
    ``use_gravity``: level each scan by the sequence's gravity.txt (IMU up directions) when it has one.
    ``submap``: each keyframe is the scan merged with earlier ones by the sequence's poses (``findernet.submap``).
    """
    from tqdm import tqdm

    database = detector.database
    poses = sequence.require_poses() if use_poses else None
    times = sequence.times
    gravity = sequence.gravity if use_gravity else None
    frame_ids = [int(f) for f in sequence.frame_ids]
    settings = detection_settings(detector, exclusion, use_poses, exhaustive, gravity is not None, submap)
    merged_by = merge_poses(sequence, submap)
    _check_settings(database, settings, resume)
    run = _resumed_run(database, frame_ids) if resume else SequenceRun()
    position = {frame: k for k, frame in enumerate(frame_ids)}
    # sequence position of each stored keyframe, in insertion order (keyframes from elsewhere come first)
    stored = [position[i] for i in database.ids.tolist()] if resume else [-math.inf] * len(database)
    if on_scan is not None:
        on_scan(run)
    start = len(run.frame_ids)
    for k in tqdm(
        range(start, len(sequence)),
        desc="detect",
        unit="scan",
        initial=start,
        total=len(sequence),
        disable=not progress,
    ):
        frame_id = frame_ids[k]
        if keyframes is None:
            path = sequence.scan_paths[k]
            try:
                keyframe = detector.make_keyframe(
                    path if merged_by is None else submap_scan(sequence, k, submap, merged_by),
                    frame_id,
                    None if poses is None else poses[k],
                    None if times is None else float(times[k]),
                    str(path),
                    None if gravity is None else gravity[k],
                )
            except SKIPPABLE as exc:
                if not skip_invalid:
                    raise
                skipped = SkippedScan(frame_id, str(path), type(exc).__name__, str(exc))
                log.warning("scan %d skipped: %s", frame_id, exc)
                database.add_note(frame_id, _note(skipped=skipped))
                run.record(frame_id, skipped=skipped)
                if on_scan is not None:
                    on_scan(run)
                continue
        else:
            keyframe = keyframes[k]
        front = {name: detector.timings.seconds[name] if keyframes is None else 0.0 for name in FRONT_END}
        match = seconds = None
        eligible = bisect.bisect_left(stored, k - exclusion)
        if eligible:
            matches = detector.query(
                keyframe,
                keyframe.pose_prior if use_poses else None,
                exclude_recent=len(stored) - eligible,
                exhaustive=exhaustive,
            )
            match = matches[0] if matches else None
            seconds = {**detector.timings.seconds, **front}
            seconds["total"] += sum(front.values())
        detector.add(keyframe, _note(match, seconds))
        stored.append(k)
        run.record(frame_id, match, seconds)
        if on_scan is not None:
            on_scan(run)
    return run
