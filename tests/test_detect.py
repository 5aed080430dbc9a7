"""LoopDetector: add/query round trip, two-stage search, exclusion, reopen, and its bad-input errors."""

from __future__ import annotations

import csv
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from findernet.cli import main
from findernet.config import CanonicalConfig
from findernet.database import PlaceDatabase, PlaceRecord
from findernet.detect import DetectionConfig, LoopDetector, Verification, detect_sequence
from findernet.errors import AmbiguousGroundError, CheckpointError, ConfigError, DatabaseError, NoGroundPlaneError
from findernet.geometry import rpy_matrix, se3, transform_points
from findernet.io import Sequence
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.models import FinderNet, ModelConfig, load_model, save_weights

KITTI = Path(__file__).resolve().parents[2] / "shared" / "data" / "kitti00_head"
if not KITTI.is_dir():
    KITTI = Path("/work/shared/data/kitti00_head")


def synthetic_scan(place: int, n_ground: int = 12000, seed: int = 0) -> np.ndarray:
    """A flat ground disc 1.7 m below the sensor with a few boxes whose layout depends on ``place``."""
    layout = np.random.default_rng(1000 + place)
    noise = np.random.default_rng(seed)
    radius = 24 * np.sqrt(noise.random(n_ground))
    angle = noise.random(n_ground) * 2 * np.pi
    ground = np.c_[radius * np.cos(angle), radius * np.sin(angle), np.full(n_ground, -1.7)]
    parts = [ground]
    for _ in range(10):
        centre = layout.uniform(-20, 20, 2)
        size = layout.uniform(1, 5, 2)
        height = layout.uniform(1, 6)
        pts = noise.random((800, 3)) * [size[0], size[1], height] + [*(centre - size / 2), -1.7]
        parts.append(pts)
    xyz = np.concatenate(parts)
    xyz += noise.normal(scale=0.01, size=xyz.shape)
    return np.c_[xyz, np.zeros(len(xyz))].astype(np.float32)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.cpu()).eval()


@pytest.fixture
def detector(model, tmp_path):
    database = PlaceDatabase(tmp_path / "places.db")
    detector = LoopDetector(model, database, DetectionConfig(top_k=2, threshold=1e9, verify=0))
    for place in range(4):
        pose = np.eye(4)
        pose[:3, 3] = [30.0 * place, 0, 0]
        detector.add_scan(synthetic_scan(place), pose_prior=pose, timestamp=float(place), keyframe_id=10 + place)
    yield detector
    database.close()


def test_query_finds_its_own_reobservation_and_its_yaw(detector):
    yaw = math.radians(30.0)
    rotated = transform_points(se3(rpy_matrix(0, 0, yaw)), synthetic_scan(2, seed=5))
    matches = detector.query(rotated)
    assert 1 <= len(matches) <= 2 and matches == sorted(matches, key=lambda m: m.distance)
    by_similarity = max(matches, key=lambda m: m.similarity)
    assert by_similarity.candidate_id == 12 and by_similarity.similarity > 0.95
    own = next(m for m in matches if m.candidate_id == 12)
    assert abs(math.degrees(math.remainder(own.yaw - yaw, 2 * math.pi))) < 5.0
    assert own.is_loop and math.isfinite(own.distance) and own.query_id is None
    seconds = detector.timings.seconds
    assert seconds["total"] >= seconds["canonicalise"] + seconds["encode"] + seconds["rerank"] > 0


def test_verification_keeps_the_revisit_and_rejects_a_new_place(tmp_path):
    with PlaceDatabase(tmp_path / "places.db") as database:
        detector = LoopDetector(load_model("cpu"), database, DetectionConfig(top_k=4, threshold=1e9, verify=3))
        for place in range(4):
            detector.add_scan(synthetic_scan(place), keyframe_id=10 + place)
        moved = se3(rpy_matrix(0, 0, 0.5), [1.0, -0.5, 0])
        revisit = detector.query(transform_points(moved, synthetic_scan(2, seed=5)))
        elsewhere = detector.query(synthetic_scan(7, seed=5))
        seconds = detector.timings.seconds
    assert revisit[0].candidate_id == 12 and revisit[0].is_loop and revisit[0].fitness > 0.5
    assert [m.score for m in revisit[:3]] == sorted(m.score for m in revisit[:3])
    assert all(math.isfinite(m.fitness) for m in revisit[:3]) and not any(m.is_loop for m in revisit[3:])
    assert not any(m.is_loop for m in elsewhere) and elsewhere[0].fitness < revisit[0].fitness
    assert seconds["verify"] > 0


def test_verification_score_puts_accepted_and_nearer_places_first():
    weight = DetectionConfig().offset_weight
    near, far = Verification(0.6, 20.0, 1.0, True), Verification(0.65, 20.0, 9.0, True)
    rejected = Verification(0.9, 5.0, 0.0, False)
    assert near.score(weight) < far.score(weight) < rejected.score(weight)
    assert far.score(0.0) < near.score(0.0)  # without the offset term the farther view would win
    assert near.score(weight) == pytest.approx(1.0 - 0.6 + weight * 1.0)


def test_verification_ranks_the_nearer_view_of_a_place_first_and_decides_loops_by_its_score(tmp_path):
    config = DetectionConfig(top_k=4, threshold=-1e9, verify=3, verified_threshold=1.0)  # no loop by distance
    with PlaceDatabase(tmp_path / "places.db") as database:
        detector = LoopDetector(load_model("cpu"), database, config)
        detector.add_scan(synthetic_scan(2), keyframe_id=0)
        detector.add_scan(
            transform_points(se3(translation=[-8.0, 0.0, 0.0]), synthetic_scan(2, seed=3)), keyframe_id=1
        )  # the same place seen from 8 m away
        detector.add_scan(synthetic_scan(5), keyframe_id=2)
        revisit = detector.query(transform_points(se3(translation=[0.5, 0.0, 0.0]), synthetic_scan(2, seed=5)))
        elsewhere = detector.query(synthetic_scan(7, seed=5))
    by_id = {m.candidate_id: m for m in revisit}
    assert by_id[0].offset == pytest.approx(0.5, abs=0.3) and by_id[1].offset == pytest.approx(8.5, abs=0.5)
    assert revisit[0].candidate_id == 0 and revisit[0].is_loop and revisit[0].distance > config.threshold
    assert revisit[0].score == pytest.approx(revisit[0].verification)
    assert not any(m.is_loop for m in elsewhere)
    with pytest.raises(ConfigError, match="verified_threshold"):
        DetectionConfig(verified_threshold=math.nan)


def test_rerank_by_the_dyts_peak_orders_candidates_without_the_distance_head(tmp_path):
    """rerank "dyt": the candidates ordered by the DYT's correlation peak (distance = minus the peak, the learned
    distance never computed), the revisit first; loops decided by verification alone."""
    config = DetectionConfig(top_k=4, verify=2, verified_threshold=0.75, rerank="dyt")
    with PlaceDatabase(tmp_path / "places.db") as database:
        model = load_model("cpu")
        detector = LoopDetector(model, database, config)
        for place in range(4):
            detector.add_scan(synthetic_scan(place), keyframe_id=10 + place)
        moved = se3(rpy_matrix(0, 0, 0.5), [1.0, -0.5, 0])
        revisit = detector.query(transform_points(moved, synthetic_scan(2, seed=5)))
        query = detector.make_keyframe(transform_points(moved, synthetic_scan(2, seed=5)), keyframe_id=99)
        candidate = database.get(revisit[0].candidate_id)
    with torch.inference_mode():
        yaw, peak = model.align_scored(*(torch.from_numpy(k.latent)[None] for k in (query, candidate)))
    assert revisit[0].distance == pytest.approx(-float(peak[0]), rel=1e-5)
    assert revisit[0].yaw == pytest.approx(float(yaw[0]), abs=1e-5)
    assert revisit[0].candidate_id == 12 and revisit[0].is_loop and revisit[0].distance < 0
    assert [m.distance for m in revisit[2:]] == sorted(m.distance for m in revisit[2:])
    assert not any(m.is_loop for m in revisit[2:])  # beyond verify: never a loop
    with pytest.raises(ConfigError, match="rerank"):
        DetectionConfig(rerank="dyt")  # nothing would decide a loop
    with pytest.raises(ConfigError, match="rerank"):
        DetectionConfig(rerank="nearest")


def test_the_screen_keeps_the_descriptor_candidates_the_coarse_dyt_finds_most_alike(detector, model):
    """Without a prior the FAISS search goes ``screen`` deep and the top_k most alike by FinderNet.screen go on;
    screen 0 (or <= top_k) keeps the descriptor's top_k; a pose prior's candidates are never screened."""
    query = detector.make_keyframe(transform_points(se3(rpy_matrix(0, 0, 0.4)), synthetic_scan(1, seed=3)), -1)
    database = detector.database
    with torch.inference_mode():
        keep, _ = model.screen(
            torch.from_numpy(query.latent)[None], torch.from_numpy(database.latents(database.ids)), 2
        )
    screened = {int(database.ids[k]) for k in keep}
    assert {m.candidate_id for m in detector.query(query)} == screened and detector.timings.seconds["screen"] > 0
    detector.config = replace(detector.config, screen=0)
    nearest = database.ids[np.argsort(-(database.descriptors @ query.descriptor))[:2]]
    assert {m.candidate_id for m in detector.query(query)} == {int(k) for k in nearest}
    assert detector.timings.seconds["screen"] == 0
    with pytest.raises(ConfigError, match="screen"):
        DetectionConfig(screen=-1)
    with pytest.raises(ConfigError, match="screen_grid"):
        DetectionConfig(screen_grid="finest")


def test_a_fast_screen_keeps_its_own_choice_and_the_search_scores_it_unchanged(detector, model):
    """On the "fast" grid the detector keeps what FinderNet.screen keeps on it, and the search (computing its own
    coarse stage) scores those candidates as it scores them unscreened."""
    query = detector.make_keyframe(transform_points(se3(rpy_matrix(0, 0, 0.4)), synthetic_scan(1, seed=3)), -1)
    database = detector.database
    with torch.inference_mode():
        keep, coarse = model.screen(
            torch.from_numpy(query.latent)[None], torch.from_numpy(database.latents(database.ids)), 2, "fast"
        )
    assert coarse is None
    detector.config = replace(detector.config, screen_grid="fast")
    screened = detector.query(query)
    assert {m.candidate_id for m in screened} == {int(database.ids[k]) for k in keep}
    detector.config = replace(detector.config, screen=0, top_k=len(database))
    alone = {m.candidate_id: m for m in detector.query(query)}
    for match in screened:
        assert match.distance == pytest.approx(alone[match.candidate_id].distance, rel=1e-5)
        assert match.yaw == pytest.approx(alone[match.candidate_id].yaw, abs=1e-5)


def test_pose_prior_limits_candidates_to_the_radius(detector):
    prior = np.eye(4)
    prior[:3, 3] = [62.0, 5.0, 0.0]
    matches = detector.query(synthetic_scan(2, seed=9), pose_prior=prior)
    assert [m.candidate_id for m in matches] == [12]
    assert matches[0].prior_distance == pytest.approx(math.hypot(2.0, 5.0))
    far = np.eye(4)
    far[:3, 3] = [500.0, 0, 0]
    assert detector.query(synthetic_scan(2, seed=9), pose_prior=far) == []


def test_exclusion_and_exhaustive_and_reopen(detector, model):
    keyframe = detector.database.get(13)  # has a stored prior, which a query does not use implicitly
    recent_excluded = detector.query(keyframe, exclude_recent=1, exhaustive=True)
    assert sorted(m.candidate_id for m in recent_excluded) == [10, 11, 12]
    assert detector.query(keyframe, exclude_recent=4) == []
    path = detector.database.path
    detector.database.close()
    with PlaceDatabase(path, create=False) as reopened:
        again = LoopDetector(model, reopened, detector.config)
        assert again.index.ntotal == 4
        first = again.query(keyframe)
        assert max(first, key=lambda m: m.similarity).candidate_id == 13


def test_empty_database_and_ground_less_scan_are_clear_errors(model, tmp_path):
    with PlaceDatabase(tmp_path / "empty.db") as database:
        detector = LoopDetector(model, database)
        with pytest.raises(DatabaseError, match="empty"):
            detector.query(synthetic_scan(0))
        rng = np.random.default_rng(0)
        sky = rng.normal(size=(5000, 3)) * 10
        sky[:, 2] = np.abs(sky[:, 2]) + 1.0  # everything above the sensor: no ground below it
        path = tmp_path / "no_ground.bin"
        write_kitti_bin(path, np.c_[sky, np.zeros(len(sky))].astype(np.float32))
        with pytest.raises(NoGroundPlaneError, match="no_ground.bin"):
            detector.add_scan(path)
        ambiguous = LoopDetector(model, database, canonical_config=CanonicalConfig(min_ground_share=0.99))
        with pytest.raises(AmbiguousGroundError, match=r"place_0: ground ambiguous: .* fewer than .*99\.0%"):
            ambiguous.add_scan(synthetic_scan(0), source="place_0")  # the type kept, the scan named
        assert len(database) == 0


def test_database_of_another_configuration_is_refused(model, tmp_path):
    with PlaceDatabase(tmp_path / "other.db") as database:
        database.add(PlaceRecord(id=0, latent=np.zeros((4, 125, 125), np.float32), descriptor=np.ones(8, np.float32)))
        with pytest.raises(DatabaseError, match="125"):
            LoopDetector(model, database)


@pytest.fixture
def revisit_sequence(tmp_path) -> Path:
    """Seven synthetic scans 30 m apart along x; the last one revisits place 1."""
    places = [0, 1, 2, 3, 4, 5, 1]
    root = tmp_path / "seq"
    (root / "velodyne").mkdir(parents=True)
    poses = []
    for k, place in enumerate(places):
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", synthetic_scan(place, seed=k))
        pose = np.eye(4)
        pose[:3, 3] = [30.0 * place, 0, 0]
        poses.append(pose)
    write_poses(root / "poses.txt", np.array(poses))
    return root


def test_detect_sequence_finds_the_revisit(model, revisit_sequence, tmp_path):
    sequence = Sequence.open(revisit_sequence)
    with PlaceDatabase(tmp_path / "seq.db") as database:
        detector = LoopDetector(model, database, DetectionConfig(top_k=1, threshold=1e9, verify=0))
        run = detect_sequence(detector, sequence, exclusion=2, progress=False)
    assert run.best[:3] == [None, None, None]
    assert run.best[-1].candidate_id == 1 and run.best[-1].query_id == 6
    assert len(run.timings) == len(sequence) - 3


def test_detect_command_writes_loops_and_report(model, revisit_sequence, tmp_path):
    weights = save_weights(model, tmp_path / "random.safetensors")
    out = tmp_path / "out"
    argv = [
        "detect",
        "--sequence",
        str(revisit_sequence),
        "--out",
        str(out),
        "--weights",
        str(weights),
        "--exclusion",
        "2",
        "--threshold",
        "1e9",
        "--use-poses",
        "--verify",
        "0",
    ]
    assert main(argv) == 0
    report = json.loads((out / "report.json").read_text())
    assert {"sequence", "config", "findernet_version", "n_queries", "loops", "median_ms"} <= set(report)
    # pose priors 30 m apart and a 15 m radius: only the revisit has a candidate at all
    assert report["n_queries"] == 4 and report["loops"] == 1 and report["loops_correct"] == 1
    assert report["n_revisits"] == 1 and report["p1"]["recall_at_1"] == 1.0
    with open(out / "loops.csv") as handle:
        rows = list(csv.reader(handle))
    assert rows[0] == ["query", "match", "distance", "yaw_deg", "fitness", "offset_m"] and rows[-1][:2] == ["6", "1"]
    assert main(argv) == 2  # the database from the first run is not silently reused
    low = tmp_path / "bfloat16"
    assert main([*argv[:4], str(low), *argv[5:], "--precision", "bfloat16"]) == 0
    assert (low / "loops.csv").read_text().splitlines()[-1].split(",")[:2] == ["6", "1"]
    assert "precision: bfloat16" in (low / "config.yaml").read_text()


def test_detect_levels_by_the_sequences_gravity_and_skips_a_scan_its_imu_contradicts(model, revisit_sequence, tmp_path):
    up = np.tile([0.0, 0.0, 9.81], (7, 1))
    up[4] = [0.0, 9.81, 0.0]  # scan 4's IMU says up is along y: its ground disagrees
    np.savetxt(revisit_sequence / "gravity.txt", up)
    weights = save_weights(model, tmp_path / "random.safetensors")
    argv = ["detect", "--sequence", str(revisit_sequence), "--weights", str(weights), "--exclusion", "2"]
    assert main([*argv, "--out", str(tmp_path / "imu"), "--threshold", "1e9", "--verify", "0"]) == 0
    report = json.loads((tmp_path / "imu" / "report.json").read_text())
    assert report["config"]["levelling"] == "ground plane within the IMU's gravity (gravity.txt)"
    (skipped,) = report["skipped"]["scans"]
    assert skipped["frame"] == 4 and "disagrees with the IMU" in skipped["reason"]
    assert report["n_keyframes"] == 6
    assert main([*argv, "--out", str(tmp_path / "blind"), "--no-gravity", "--submap-scans", "2"]) == 0
    report = json.loads((tmp_path / "blind" / "report.json").read_text())
    assert report["config"]["levelling"] == "ground plane" and report["skipped"]["count"] == 0
    assert report["config"]["submap"]["scans"] == 2
    with PlaceDatabase(tmp_path / "blind" / "places.db") as database:  # two scans per keyframe: a resume must agree
        assert json.loads(database.meta["detect_settings"])["submap"]["scans"] == 2
    resumed = [*argv, "--out", str(tmp_path / "blind"), "--no-gravity", "--resume"]
    assert main(resumed) == 2  # a run of single-scan keyframes does not continue a database of submaps


@pytest.fixture(scope="module")
def trained():
    """The shipped cpu weights (skipped where they are not installed)."""
    try:
        return load_model("cpu")
    except CheckpointError as exc:
        pytest.skip(f"no shipped weights: {exc}")


def test_trained_rerank_puts_the_reobservation_first(trained, tmp_path):
    with PlaceDatabase(tmp_path / "trained.db") as database:
        detector = LoopDetector(trained, database, DetectionConfig(top_k=4))
        for place in range(4):
            detector.add_scan(synthetic_scan(place), keyframe_id=place)
        query = transform_points(se3(rpy_matrix(0, 0, math.radians(30.0))), synthetic_scan(2, seed=5))
        matches = detector.query(query)
    assert [m.candidate_id for m in matches][0] == 2 and len(matches) == 4
    assert abs(matches[0].yaw_deg - 30.0) < 3.0 and matches[0].distance < matches[1].distance


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI frames not present")
def test_real_kitti_frame_against_a_perturbed_copy(model, tmp_path):
    """Stage (a) alone (random re-ranking weights): the descriptor finds the frame and the DYT its yaw."""
    sequence = Sequence.open(KITTI)
    with PlaceDatabase(tmp_path / "kitti.db") as database:
        detector = LoopDetector(model, database, DetectionConfig(top_k=3, threshold=1e9))
        for k in (0, 5, 11):
            detector.add_scan(sequence.scan_paths[k], keyframe_id=int(sequence.frame_ids[k]))
        matches = detector.query(perturbed_copy(sequence.scan(5), yaw_deg=0.0))
    best = max(matches, key=lambda m: m.similarity)
    assert best.candidate_id == 5 and abs(best.yaw_deg) < 3.0


@pytest.mark.skipif(not KITTI.is_dir(), reason="shared KITTI frames not present")
def test_trained_real_kitti_frame_against_a_rotated_perturbed_copy(trained, tmp_path):
    sequence = Sequence.open(KITTI)
    with PlaceDatabase(tmp_path / "kitti.db") as database:
        detector = LoopDetector(trained, database, DetectionConfig(top_k=3))
        for k in (0, 5, 11):  # frames 0 and 11 are 4.3 m and 8.6 m from frame 5
            detector.add_scan(sequence.scan_paths[k], keyframe_id=int(sequence.frame_ids[k]))
        matches = detector.query(perturbed_copy(sequence.scan(5), yaw_deg=-60.0))
    assert matches[0].candidate_id == 5 and abs(matches[0].yaw_deg + 60.0) < 3.0


def perturbed_copy(points: np.ndarray, yaw_deg: float) -> np.ndarray:
    """90 % of the points, 2 cm noise, the sensor turned by ``yaw_deg``."""
    rng = np.random.default_rng(0)
    copy = points[rng.permutation(len(points))[: int(0.9 * len(points))]].copy()
    copy[:, :3] += rng.normal(scale=0.02, size=(len(copy), 3))
    return transform_points(se3(rpy_matrix(0, 0, math.radians(yaw_deg))), copy)


def test_a_repeated_query_reads_and_decodes_its_candidates_once(detector, monkeypatch):
    """The detector keeps its candidates' latents and its verified candidates' decoded DEMs: asked again, it reads
    no latent from the store, decodes only the query's DEM, and returns the same matches."""
    from findernet.detect import detector as module

    detector.config = replace(detector.config, verify=2, screen=4)
    reads, decoded = [], []
    latents, decode = detector.database.latents, module.decode_latents
    monkeypatch.setattr(detector.database, "latents", lambda ids: reads.append(len(ids)) or latents(ids))
    monkeypatch.setattr(
        module, "decode_latents", lambda model, batch: decoded.append(len(batch)) or decode(model, batch)
    )
    query = transform_points(se3(rpy_matrix(0, 0, 0.4)), synthetic_scan(1, seed=3))
    first = detector.query(query)
    assert reads == [4] and decoded == [1, 2]  # the screen's four; the query's DEM, then the two verified
    reads.clear(), decoded.clear()
    assert repr(detector.query(query)) == repr(first) and reads == [] and decoded == [1]  # repr: NaN == NaN
