"""The inverted file saved beside a store: reopening loads it, a stale one is extended, a damaged, foreign or
differently-built one is rebuilt (never parsed unverified)."""

from __future__ import annotations

import json
import logging

import faiss
import numpy as np
import pytest
import torch

from findernet.database import PlaceDatabase, derived_path
from findernet.detect import INDEX_FILE, DetectionConfig, IndexConfig, LoopDetector
from findernet.models import FinderNet, ModelConfig
from test_index import clustered, keyframes

POLICY = IndexConfig(flat_max=320, nlist=8, nprobe=4)


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.cpu()).eval()


def open_detector(model, path, index: IndexConfig = POLICY, save_every: int = 100) -> LoopDetector:
    return LoopDetector(
        model, PlaceDatabase(path), DetectionConfig(top_k=10, verify=0, index=index), save_every=save_every
    )


@pytest.fixture
def saved(model, tmp_path):
    """A 400-keyframe store whose index was saved when a detector opened it: its path, descriptors, and that
    detector's index (serialized) and search results."""
    descriptors = clustered(400, np.random.default_rng(0))
    path = tmp_path / "p.db"
    with PlaceDatabase(path) as database:
        database.add_many(keyframes(model, descriptors))
    detector = open_detector(model, path)
    assert detector.index_loaded == 0 and derived_path(path, INDEX_FILE).is_file()  # built, then saved
    built = faiss.serialize_index(detector.index), results(detector, descriptors[::17])
    detector.database.close()
    return path, descriptors, built


def results(detector: LoopDetector, queries: np.ndarray) -> list:
    return [detector.nearest_descriptors(q, len(detector.database))[0].tolist() for q in queries]


def test_reopening_loads_the_saved_index_with_the_same_results(model, saved):
    path, descriptors, (index_bytes, before) = saved
    loaded = open_detector(model, path)
    assert loaded.index_loaded == 400 and isinstance(loaded.index, faiss.IndexIVFFlat)
    assert np.array_equal(faiss.serialize_index(loaded.index), index_bytes)
    assert results(loaded, descriptors[::17]) == before
    loaded.database.close()


def test_a_stale_index_is_extended_with_the_keyframes_stored_since(model, saved):
    path, _, _ = saved
    more = clustered(40, np.random.default_rng(1))
    with PlaceDatabase(path) as database:
        database.add_many(keyframes(model, more, first_id=400))
    detector = open_detector(model, path)
    assert detector.index_loaded == 400 and detector.index.ntotal == 440  # 40 < save_every: not saved again
    assert detector.nearest_descriptors(more[5], 440)[0][0] == 405
    assert json.loads(detector.database.meta["derived.ivf"])["rows"] == 400
    for keyframe in keyframes(model, clustered(60, np.random.default_rng(2)), first_id=440):
        detector.add(keyframe)  # the 100th unsaved keyframe saves the index
    assert json.loads(detector.database.meta["derived.ivf"])["rows"] == 500
    detector.database.close()
    assert open_detector(model, path).index_loaded == 500


@pytest.mark.parametrize("damage", ["flip", "truncate", "foreign", "missing"])
def test_a_damaged_or_foreign_index_is_rebuilt_with_a_warning(model, saved, tmp_path, caplog, monkeypatch, damage):
    path, descriptors, _ = saved
    index_file = path.with_name(f"{path.name}.ivf")
    if damage == "flip":
        data = bytearray(index_file.read_bytes())
        data[len(data) // 2] ^= 0xFF
        index_file.write_bytes(bytes(data))
    elif damage == "missing":
        index_file.unlink()
    elif damage == "truncate":
        index_file.write_bytes(index_file.read_bytes()[:1000])
    else:  # a valid index of another store, copied over this one's
        other = tmp_path / "other.db"
        with PlaceDatabase(other) as database:
            database.add_many(keyframes(model, clustered(400, np.random.default_rng(9))))
        open_detector(model, other).database.close()
        index_file.write_bytes(other.with_name("other.db.ivf").read_bytes())
    parsed = []
    monkeypatch.setattr(faiss, "read_index", lambda *a: parsed.append(a))
    with caplog.at_level(logging.WARNING, logger="findernet"):
        detector = open_detector(model, path, save_every=10**9)
    assert not parsed  # FAISS never saw the unverified file
    assert detector.index_loaded == 0 and detector.index.ntotal == 400
    assert any("rebuilding it" in r.getMessage() for r in caplog.records)
    assert detector.nearest_descriptors(descriptors[7], 400)[0][0] == 7
    detector.database.close()


def test_an_index_built_with_other_settings_or_a_flat_store_is_not_loaded(model, saved):
    path, _, _ = saved
    other = open_detector(model, path, index=IndexConfig(flat_max=320, nlist=4, nprobe=2))
    assert other.index_loaded == 0 and other.index.nlist == 4
    other.database.close()  # ... and saved its own index, which the first settings now rebuild in turn
    assert open_detector(model, path).index_loaded == 0
    flat = open_detector(model, path, index=IndexConfig(flat_max=1000, nlist=8, nprobe=4))
    assert isinstance(flat.index, faiss.IndexFlatIP) and flat.index_loaded == 0
    flat.database.close()


def test_an_unwritable_index_is_a_warning_not_a_failure(model, saved, caplog, monkeypatch):
    path, _, _ = saved

    def fail(*args):
        raise RuntimeError("Error: 'f' failed: could not open for writing")

    monkeypatch.setattr(faiss, "write_index", fail)
    with caplog.at_level(logging.WARNING, logger="findernet"):
        detector = open_detector(model, path, index=IndexConfig(flat_max=320, nlist=4, nprobe=2))
    assert detector.index.ntotal == 400 and any("could not write" in r.getMessage() for r in caplog.records)
    assert not path.with_name(f"{path.name}.ivf.tmp").exists()
    detector.database.close()
