"""Held-out simulated evaluation sets: disjoint from the training recipe, each holding out one factor, with
revisits; the tiny sets materialise in seconds and are not generated twice."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from findernet.errors import ConfigError
from findernet.eval.heldout import (
    HELD_OUT_SETS,
    MIN_REVISIT_QUERIES,
    PLATFORM_SETS,
    SMALL_SETS,
    HeldOutOverlapError,
    HeldOutSet,
    all_sets,
    assert_disjoint,
    materialise,
    planned_revisit_queries,
    sequence_summary,
    training_specs,
)
from findernet.io import Sequence
from findernet.sim import plan_trajectories
from findernet.train import RECIPE_CALIBRATION, RECIPE_PLATFORM_SEQUENCES, RECIPE_SEQUENCES


def test_held_out_sets_are_disjoint_from_the_training_recipe():
    assert_disjoint()  # defaults: every set against the recipe's training, validation and calibration sequences
    assert_disjoint(HELD_OUT_SETS, RECIPE_SEQUENCES)
    recipe = RECIPE_SEQUENCES + RECIPE_PLATFORM_SEQUENCES + RECIPE_CALIBRATION
    assert {t["seed"] for t in training_specs()} == {spec["seed"] for _, spec in recipe}
    assert len({spec["seed"] for _, spec in recipe}) == len(recipe)  # no two recipe sequences share a world
    assert all(100 <= s.seed < 300 for s in all_sets())
    assert all(spec["seed"] >= 300 for _, spec in recipe)
    assert len({s.name for s in all_sets()}) == len({s.seed for s in all_sets()}) == len(all_sets())


def test_the_platform_evaluation_flights_are_kept_out_of_training_too():
    names = [s.name for s in PLATFORM_SETS[:4]]
    assert names == ["platform_drone41", "platform_drone42", "platform_drone43", "platform_drone_low44"]
    assert {s.seed for s in PLATFORM_SETS} == set(range(41, 47))
    walker = next(s for s in PLATFORM_SETS if s.name == "platform_handheld42")
    assert walker.simulate_kwargs == dict(trajectory="handheld", frames=400, seed=42, imu_noise_deg=0.5)
    # a training flight of another world and another platform but an evaluation flight's seed is caught
    with pytest.raises(HeldOutOverlapError, match="platform_drone42: same seed 42"):
        assert_disjoint(recipe=[*RECIPE_SEQUENCES, ("train_drone", dict(world="suburb", trajectory="legged", seed=42))])


def test_adding_a_held_out_spec_to_the_recipe_is_caught():
    held = HELD_OUT_SETS[0]
    with pytest.raises(HeldOutOverlapError, match="same name"):
        assert_disjoint(recipe=[*RECIPE_SEQUENCES, (held.name, held.simulate_kwargs)])
    with pytest.raises(HeldOutOverlapError, match=r"same \(world, sensor, seed\)"):
        assert_disjoint(recipe=[*RECIPE_SEQUENCES, ("train_more", dict(held.simulate_kwargs))])
    # another world style of the same seed shares the street grid, terrain and route
    with pytest.raises(HeldOutOverlapError, match="same seed 101"):
        assert_disjoint(recipe=[*RECIPE_SEQUENCES, ("train_park", dict(world="park", sensor="vlp16", seed=101))])
    # and a held-out set reusing a training seed is caught the other way round
    town301 = HeldOutSet(
        "heldout_town301", dict(world="suburb", sensor="hdl32", trajectory="loop", frames=50, seed=301)
    )
    with pytest.raises(HeldOutOverlapError, match="corpus_town_hdl64"):
        assert_disjoint([town301])
    park322 = HeldOutSet("heldout_park322", dict(world="park", sensor="hdl32", trajectory="loop", frames=50, seed=322))
    with pytest.raises(HeldOutOverlapError, match="dev_park_vlp16_change"):  # calibration sets count too
        assert_disjoint([park322])
    with pytest.raises(ConfigError, match="unknown post-processing"):
        HeldOutSet("bad", dict(seed=200), post={"blur": 1})


def test_full_sets_hold_out_each_factor_with_real_revisits():
    kwargs = {s.name: s.kwargs() for s in HELD_OUT_SETS}
    sensors = {k["sensor"] for k in kwargs.values()}
    assert {"hdl32", "os1-64", "livox"} <= sensors
    assert {"hdl32", "os1-64", "livox"}.isdisjoint(t["sensor"] for t in training_specs())
    assert any(0 < k.get("voxel", 0) for k in kwargs.values())
    assert any(
        k.get("trajectory_options", {}).get("opening") == "reverse" and k["trajectory_options"]["lane"][0] >= 1.5
        for k in kwargs.values()
    )
    assert any(
        k.get("world_options", {}).get("scene_change", 0) > 0 and k["world_options"].get("vegetation_change", 0) > 0
        for k in kwargs.values()
    )
    assert any(k.get("terrain") == "hilly" for k in kwargs.values())
    for held in HELD_OUT_SETS:
        assert 150 <= held.simulate_kwargs["frames"] <= 300 and held.holds_out and held.description
        assert planned_revisit_queries(held) >= MIN_REVISIT_QUERIES, held.name
    for held in SMALL_SETS:
        assert held.small and held.simulate_kwargs["frames"] <= 60 and planned_revisit_queries(held) > 0


def test_tiny_held_out_sets_materialise_once_with_revisits(tmp_path):
    livox, keyframes = SMALL_SETS
    folder = materialise(livox, tmp_path)
    assert folder == tmp_path / livox.name
    summary = sequence_summary(folder)
    assert summary["frames"] == 60 and summary["revisit_queries"] >= 5
    assert summary["revisit_queries"] == planned_revisit_queries(livox)  # the plan is the drive
    np.testing.assert_allclose(Sequence.open(folder).poses, plan_trajectories(**livox.kwargs())[0].poses, atol=1e-4)
    info = json.loads((folder / "world.json").read_text())
    assert info["sensor"]["name"] == "livox" and info["seed"] == livox.seed
    stamp = (folder / "velodyne" / "000000.bin").stat().st_mtime_ns
    assert materialise(livox.name, tmp_path) == folder  # current: skipped
    assert (folder / "velodyne" / "000000.bin").stat().st_mtime_ns == stamp

    sparse = sequence_summary(materialise(keyframes, tmp_path))
    assert 2000 <= sparse["points_median"] <= 5000 and sparse["revisit_queries"] >= 5

    # a folder made with other parameters is generated again
    info["parameters"]["frames"] = 59
    (folder / "world.json").write_text(json.dumps(info))
    materialise(livox, tmp_path)
    assert json.loads((folder / "world.json").read_text())["parameters"]["frames"] == 60
    # but a folder holding anything else is never overwritten
    (folder / "notes.txt").write_text("mine")
    (folder / "world.json").unlink()
    with pytest.raises(ConfigError, match="not overwriting"):
        materialise(livox, tmp_path)
    assert (folder / "notes.txt").is_file() and np.any([p.suffix == ".bin" for p in (folder / "velodyne").iterdir()])


def test_the_dyt_development_drives_are_neither_trained_on_nor_in_the_suite():
    """benchmarks/dyt_dev.py's drives (what the search DYT's settings were chosen on) share no seed with training or
    with any evaluation set."""
    path = Path(__file__).resolve().parents[2] / "benchmarks" / "dyt_dev.py"
    spec = importlib.util.spec_from_file_location("dyt_dev", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    drives = [
        (f"dyt_dev_{world}_{seed}", dict(world=world, sensor="hdl32", trajectory=trajectory, seed=seed))
        for world, trajectory, seed, _, _ in module.DRIVES
    ]
    assert len(drives) == 6
    assert_disjoint(held_out=drives)  # against the recipe's training, validation and calibration sequences
    evaluation = [(s.name, s.simulate_kwargs) if isinstance(s, HeldOutSet) else s for s in all_sets() + PLATFORM_SETS]
    assert_disjoint(held_out=drives, recipe=evaluation)
