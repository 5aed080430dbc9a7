"""A tiny training run on a synthetic sequence lowers the loss, writes its outputs and resumes."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch

from findernet.apps.train import run_train
from findernet.errors import ConfigError
from findernet.geometry import rpy_matrix, se3
from findernet.io.kitti import write_kitti_bin
from findernet.io.sequence import write_poses
from findernet.train import DescriptorTrainConfig, TrainConfig, TripletMiner, load_sequence, train


def _world(seed: int = 5) -> np.ndarray:
    """Box tops (x, y, height) scattered over 80 x 40 m, 0.2 m apart."""
    rng = np.random.default_rng(seed)
    parts = []
    for _ in range(90):
        cx, cy = rng.uniform(-25, 50), rng.uniform(-20, 20)
        sx, sy, h = rng.uniform(1, 5), rng.uniform(1, 5), rng.uniform(0.8, 6)
        gx, gy = np.meshgrid(np.arange(cx, cx + sx, 0.2), np.arange(cy, cy + sy, 0.2), indexing="ij")
        parts.append(np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, h)], 1))
    return np.concatenate(parts)


def write_sequence(root, frames: int = 28, sensor_height: float = 1.7):
    """Out along +x at 1.5 m per frame, then back on a 1 m offset lane facing -x (revisits)."""
    world = _world()
    ground = np.stack(np.meshgrid(np.arange(-30, 30, 0.4), np.arange(-30, 30, 0.4)), -1).reshape(-1, 2)
    half = frames // 2
    poses = []
    (root / "velodyne").mkdir(parents=True)
    for k in range(frames):
        out = k < half
        x = 1.5 * k if out else 1.5 * (frames - 1 - k) + 0.5
        pose = se3(rpy_matrix(0, 0, 0.0 if out else np.pi), [x, 0.0 if out else 1.0, sensor_height])
        local = (world - pose[:3, 3] * [1, 1, 0]) @ pose[:3, :3]  # heights stay heights (yaw only)
        local = local[np.hypot(local[:, 0], local[:, 1]) < 30]
        points = np.concatenate([np.c_[ground, np.zeros(len(ground))], local])
        points[:, 2] -= sensor_height
        write_kitti_bin(root / "velodyne" / f"{k:06d}.bin", np.c_[points, np.zeros(len(points))].astype(np.float32))
        poses.append(pose)
    write_poses(root / "poses.txt", np.array(poses))
    return root


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("train") / "seq")


TINY = TrainConfig(
    epochs=3,
    batch_size=4,
    triplets_per_epoch=8,
    lr=3e-3,
    hard_after=1,
    hard_candidates=2,
    val_exclusion=4,
    val_max_frames=12,
    seed=1,
)


@pytest.fixture(autouse=True)
def one_thread():
    """Tiny batches run fastest (and least disturbed by other jobs) on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_miner_respects_distances(sequence):
    from findernet.models import ModelConfig

    data = load_sequence(sequence, ModelConfig.cpu().dem, progress=False)
    miner = TripletMiner([data], TINY)
    for _, a, p, negatives in miner.sample(50, np.random.default_rng(0), candidates=3):
        assert np.linalg.norm(data.positions[a] - data.positions[p]) < TINY.positive_m
        assert abs(int(data.frame_ids[a]) - int(data.frame_ids[p])) >= TINY.positive_gap
        for n in negatives:
            assert np.linalg.norm(data.positions[a, :2] - data.positions[n, :2]) > TINY.negative_m


def test_tiny_training_lowers_loss_and_resumes(sequence, tmp_path):
    report = run_train(
        sequences=[sequence], val=sequence, out=tmp_path, model="cpu", config=TINY, progress=False
    ).report
    rows = report["metrics"]
    assert len(rows) == 3
    assert rows[-1]["loss"] < rows[0]["loss"]
    assert 0.0 <= rows[-1]["val_ap_p1"] <= 1.0
    for name in (
        "checkpoint.safetensors",
        "optimizer.safetensors",
        "state.json",
        "metrics.csv",
        "curves.png",
        "report.json",
    ):
        assert (tmp_path / name).is_file(), name
    assert list(csv.DictReader(open(tmp_path / "metrics.csv")))[-1]["epoch"] == "3"
    assert any(p.suffix == ".npy" for p in (tmp_path / "cache").iterdir())
    longer = TrainConfig(**{**TINY.__dict__, "epochs": 4})
    resumed = run_train(
        sequences=[sequence], val=sequence, out=tmp_path, model="cpu", config=longer, resume=True, progress=False
    ).report
    assert [r["epoch"] for r in resumed["metrics"]] == [1, 2, 3, 4]
    assert resumed["metrics"][:3] == rows
    with pytest.raises(ConfigError, match="other settings"):
        train(
            [sequence],
            sequence,
            tmp_path,
            "cpu",
            TrainConfig(**{**TINY.__dict__, "lr": 0.1}),
            resume=True,
            progress=False,
        )


def test_visibility_masks_hide_a_sector_and_thin_cells():
    from findernet.train.augment import sector_azimuths, visibility_masks

    torch.manual_seed(0)
    assert torch.equal(visibility_masks(3, 40, 0.0, 0.0), torch.ones(3, 1, 40, 40))
    sectors = visibility_masks(200, 40, 1.0, 0.0)
    hidden = 1 - sectors.mean(dim=(1, 2, 3))  # a 30-120 deg sector: 1/12-1/3 of the cells
    assert hidden.min() > 0.06 and hidden.max() < 0.40  # a square grid: diagonal sectors hold more cells
    azimuth = sector_azimuths(40)
    for mask in sectors[:5, 0]:  # what is hidden is one contiguous arc of azimuths
        angles = torch.sort(azimuth[mask == 0]).values
        gaps = torch.diff(torch.cat([angles, angles[:1] + 2 * np.pi]))
        assert (gaps > np.radians(10)).sum() == 1
    thinned = visibility_masks(400, 40, 0.0, 0.5)
    share = 1 - thinned.mean(dim=(1, 2, 3))
    assert share.max() < 0.55 and 0.2 < share.mean() < 0.3  # uniform in [0, 0.5): mean 0.25
    torch.manual_seed(3)
    first = visibility_masks(4, 40, 0.5, 0.3)
    torch.manual_seed(3)
    assert torch.equal(first, visibility_masks(4, 40, 0.5, 0.3))


def test_augmented_training_runs_and_checks_its_rates(sequence, tmp_path):
    config = TrainConfig(**{**TINY.__dict__, "epochs": 1, "augment_occlusion": 0.5, "augment_sparsity": 0.4})
    plain = TrainConfig(**{**TINY.__dict__, "epochs": 1})
    augmented = train([sequence], None, tmp_path / "a", "cpu", config, progress=False)
    baseline = train([sequence], None, tmp_path / "b", "cpu", plain, progress=False)
    assert augmented["metrics"][0]["loss"] != baseline["metrics"][0]["loss"]  # the DEMs it saw differ
    for bad in ({"augment_occlusion": 1.5}, {"augment_sparsity": 1.0}, {"augment_sparsity": -0.1}):
        with pytest.raises(ConfigError, match="augment_"):
            TrainConfig(**bad)


def test_descriptor_term_adds_a_hinge_on_the_global_descriptors(sequence):
    from findernet.distributed import TrainingObjective
    from findernet.models import FinderNet, ModelConfig

    torch.manual_seed(0)
    model = FinderNet(ModelConfig.cpu())
    data = load_sequence(sequence, model.config.dem, progress=False)
    dems = torch.from_numpy(data.dems[[0, 2, 20]].astype(np.float32))[:, None]
    anchors, positives, negatives = dems[[0]], dems[[1]], dems[[2]]
    plain = TrainingObjective(model, 1.0, 1.0)(anchors, positives, negatives)
    objective = TrainingObjective(model, 1.0, 1.0, descriptor_weight=2.0, descriptor_margin=0.05)
    loss, triplet, recon = objective(anchors, positives, negatives)
    assert torch.equal(triplet, plain[1]) and torch.equal(recon, plain[2])
    da, dp, dn = model.global_descriptor(model.encode(dems))
    hinge = torch.relu(((da - dp) ** 2).sum() - ((da - dn) ** 2).sum() + 0.05) / 0.05
    torch.testing.assert_close(loss, plain[0] + 2.0 * hinge)
    swapped = objective(anchors, negatives, positives)[0]  # the far scan as the positive: a larger hinge
    assert swapped > loss
    with pytest.raises(ConfigError, match="descriptor_margin"):
        TrainConfig(descriptor_margin=0.0)


def test_threshold_at_precision_takes_the_largest_precise_threshold():
    from findernet.eval.metrics import PRCurve
    from findernet.train import recipe

    curve = PRCurve(
        thresholds=np.array([1.0, 2.0, 3.0, 4.0, 5.0]),
        precision=np.array([1.0, 0.98, 0.995, 0.9, 0.8]),  # not monotone: a precise stretch after a dip
        recall=np.array([0.1, 0.3, 0.5, 0.7, 0.9]),
    )
    assert recipe.threshold_at_precision(curve, 0.99) == 3.0
    assert recipe.threshold_at_precision(curve, 0.9) == 4.0
    with pytest.raises(ConfigError, match="no threshold reaches precision 0.999 on dev"):
        recipe.threshold_at_precision(PRCurve(curve.thresholds, curve.precision * 0.99, curve.recall), 0.999, "dev")


def test_a_checkpoint_from_before_a_new_setting_resumes_with_its_default(sequence, tmp_path):
    import json

    one = TrainConfig(**{**TINY.__dict__, "epochs": 1, "hard_after": 5})
    train([sequence], None, tmp_path, "cpu", one, progress=False)
    state = json.loads((tmp_path / "state.json").read_text())
    for newer in ("augment_occlusion", "augment_sparsity", "descriptor_weight", "descriptor_margin", "distance_only"):
        del state["train_config"][newer]  # as an older findernet wrote it
    for newer in ("descriptor", "descriptor_sectors", "descriptor_width", "descriptor_dim"):
        del state["model_config"][newer]
    (tmp_path / "state.json").write_text(json.dumps(state))
    two = TrainConfig(**{**one.__dict__, "epochs": 2})
    assert [
        r["epoch"] for r in train([sequence], None, tmp_path, "cpu", two, resume=True, progress=False)["metrics"]
    ] == [1, 2]
    with pytest.raises(ConfigError, match="other settings"):  # a non-default value of the new field still differs
        train(
            [sequence],
            None,
            tmp_path,
            "cpu",
            TrainConfig(**{**two.__dict__, "augment_sparsity": 0.3}),
            resume=True,
            progress=False,
        )


def test_recipe_trains_calibrates_and_installs_weights_with_their_card(tmp_path, monkeypatch):
    import json

    from findernet.apps import train as app
    from findernet.models import load_model
    from findernet.train import recipe

    block = {"blocks": 1, "block_size": (12.0, 12.0), "margin": 20.0, "terrain_cell": 2.0}

    def drive(seed):  # 60 frames round one block: the loop closes once
        return dict(world="suburb", sensor="vlp16", frames=60, seed=seed, voxel=0.5, world_options=block)

    monkeypatch.setattr(recipe, "RECIPE_SEQUENCES", [("tiny_train", drive(401)), ("tiny_val", drive(402))])
    platform = {**drive(404), "submap": {"scans": 3, "centred": True}}  # the platform stage's data: submaps
    monkeypatch.setattr(recipe, "RECIPE_PLATFORM_SEQUENCES", [("tiny_platform", platform)])
    monkeypatch.setattr(recipe, "RECIPE_CALIBRATION", [("tiny_calibration", drive(403))])
    augment = {"augment_occlusion": 0.5, "augment_sparsity": 0.3}
    config = TrainConfig(**{**TINY.__dict__, "epochs": 1, "negative_m": 8.0, **augment})  # a 12 m block
    monkeypatch.setattr(app, "RECIPE_TRAINING", {"cpu": config})
    descriptor = DescriptorTrainConfig(
        steps=2, batch_size=4, negatives=2, val_every=2, val_exclusion=10, negative_m=8.0
    )
    monkeypatch.setattr(app, "RECIPE_DESCRIPTOR", {"cpu": descriptor})
    result = app.run_recipe(out=tmp_path / "work", models=["cpu"], install=tmp_path / "weights", platforms=True)
    card = json.loads((tmp_path / "weights" / "cpu.json").read_text())
    assert json.loads(json.dumps(result.report["cpu"])) == card
    assert [d["name"] for d in card["data"]["train"]] == ["tiny_train", "tiny_platform"]
    assert card["data"]["train"][1]["submap"] == {"scans": 3, "centred": True}
    assert set(card["training"]["frames"]) == {"tiny_train", "tiny_platform"}
    assert card["global_descriptor"]["train_frames"] == sum(card["training"]["frames"].values())
    assert card["training"]["command"].endswith(" --platforms")
    sources, validation, _ = recipe.recipe_data(tmp_path / "work" / "data")  # the shipped recipe: no platforms
    assert [s.root.name for s in sources] == ["tiny_train"] and validation.name == "tiny_val"
    assert card["data"]["validation"]["name"] == "tiny_val"
    assert [d["name"] for d in card["data"]["calibration"]] == ["tiny_calibration"]
    assert card["data"]["augmentation"] == augment
    assert card["decoder_offset"]["cells"] == card["config"]["decoder_offset"]
    calibrated = card["detection_threshold"]
    assert calibrated["precision"] == 0.99
    if calibrated["threshold"] is None:  # one epoch on 60 scans may never reach 0.99: then the card says why
        assert "no threshold reaches precision" in calibrated["error"]
    else:
        assert set(calibrated["recall"]) == {"tiny_val", "tiny_calibration"}
        assert all(0 <= r <= 1 for r in calibrated["recall"].values())
    model = load_model("cpu", weights=tmp_path / "weights" / "cpu.safetensors")
    assert model.config.decoder_offset == tuple(card["config"]["decoder_offset"])
    learned = card["global_descriptor"]
    assert model.config.descriptor == learned["kind"] == "learned"
    assert learned["descriptor_config"] == descriptor.to_dict()
    assert set(learned["validation"]["learned"]) == {"n_revisits", "recall_at_1", "recall_at_10", "recall_at_50"}


def test_the_detector_threshold_is_the_one_the_shipped_card_calibrated():
    import json

    from findernet.detect import DetectionConfig
    from findernet.models import WEIGHTS_DIR

    card = json.loads((WEIGHTS_DIR / "cpu.json").read_text())
    assert DetectionConfig().threshold == card["detection_threshold"]["threshold"]
    assert card["detection_threshold"]["precision"] == 0.99


def test_training_sources_make_submap_and_imu_levelled_dems(tmp_path):
    """A TrainingSource's submaps merge neighbouring scans (more of the ground filled in), gravity.txt levels the
    scans as detection would (scans whose ground disagrees with it give no DEM), each cached apart."""
    import shutil

    from findernet.config import SubmapConfig
    from findernet.dem import dem_from_points
    from findernet.io import Sequence
    from findernet.models import ModelConfig
    from findernet.submap import submap_scan
    from findernet.train import TrainingSource

    root = write_sequence(tmp_path / "seq", frames=12)
    dem, cache = ModelConfig.cpu().dem, tmp_path / "cache"
    single = load_sequence(root, dem, cache, progress=False)
    source = TrainingSource(root, SubmapConfig(scans=3, centred=True))
    merged = load_sequence(source, dem, cache, progress=False)
    assert merged.dems.shape == single.dems.shape
    np.testing.assert_array_equal(merged.positions, single.positions)
    assert np.count_nonzero(merged.dems) > np.count_nonzero(single.dems)
    submap = submap_scan(Sequence.open(root), 5, source.submap)  # scans 4, 5 and 6 in scan 5's frame
    np.testing.assert_array_equal(merged.dems[5], dem_from_points(submap, dem)[1].heights.astype(np.float16))
    assert len(list(cache.glob("*.dems.npy"))) == 2
    np.testing.assert_array_equal(load_sequence(source, dem, cache, progress=False).dems, merged.dems)  # cached

    level = shutil.copytree(root, tmp_path / "level")
    np.savetxt(level / "gravity.txt", np.tile([0.0, 0.0, 1.0], (12, 1)))
    np.testing.assert_allclose(load_sequence(level, dem, cache, progress=False).dems, single.dems, atol=1e-2)
    sideways = shutil.copytree(root, tmp_path / "sideways")
    np.savetxt(sideways / "gravity.txt", np.tile([1.0, 1.0, 0.0], (12, 1)))  # 90 deg off the ground
    assert len(load_sequence(sideways, dem, cache, progress=False).dems) < len(single.dems) / 2  # refused
    assert len(list(cache.glob("*.dems.npy"))) == 4  # the copies' under their own keys


def test_train_cli_reads_submap_sequences(tmp_path, capsys):
    from findernet.cli import main

    base = ["train", "--sequences", str(tmp_path), "--out", str(tmp_path / "out")]
    assert main([*base, "--submap-sequences", str(tmp_path)]) == 2
    assert "--submap-sequences needs --submap-scans of 2 or more" in capsys.readouterr().err
    assert main([*base, "--submap-scans", "20"]) == 2
    assert "--submap-scans applies to --submap-sequences" in capsys.readouterr().err


def test_training_from_init_weights_keeps_what_it_does_not_train(sequence, tmp_path):
    from findernet.models import read_weights, weights_path

    config = TrainConfig(**{**TINY.__dict__, "epochs": 1, "distance_only": True})
    report = train([sequence], None, tmp_path, "cpu", config, progress=False, init_weights=weights_path("cpu"))
    assert report["model_config"]["descriptor"] == "learned"  # the init file's config, not the named default
    before, _ = read_weights(weights_path("cpu"))
    after, _ = read_weights(tmp_path / "checkpoint.safetensors")
    changed = {key for key in before if not torch.equal(before[key], after[key])}
    assert changed and all(key.startswith(("features.", "distance_cnn.")) for key in changed)
    assert report["metrics"][0]["recon_loss"] == 0.0
    whole = TrainConfig(**{**TINY.__dict__, "epochs": 1})  # all of the network from the same init but its head
    train([sequence], None, tmp_path / "whole", "cpu", whole, progress=False, init_weights=weights_path("cpu"))
    after, _ = read_weights(tmp_path / "whole" / "checkpoint.safetensors")
    changed = {key for key in before if not torch.equal(before[key], after[key])}
    assert any(key.startswith("autoencoder.") for key in changed)
    assert not any(key.startswith("descriptor_head.") for key in changed)
    with pytest.raises(ConfigError, match="init_weights"):
        train([sequence], None, tmp_path / "none", "cpu", config, progress=False)
    with pytest.raises(ConfigError, match="descriptor_weight"):
        TrainConfig(distance_only=True, descriptor_weight=1.0)
