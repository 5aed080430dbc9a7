"""LoopDetector's FAISS index policy: flat then an inverted file by size, migration on add, exclusion window,
recall."""

from __future__ import annotations

import faiss
import numpy as np
import pytest
import torch

from findernet.database import PlaceDatabase, PlaceRecord
from findernet.detect import DetectionConfig, IndexConfig, LoopDetector
from findernet.errors import ConfigError
from findernet.models import FinderNet, ModelConfig

DIM = 64


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return FinderNet(ModelConfig.cpu()).eval()


def clustered(n: int, rng: np.random.Generator, places: int = 200) -> np.ndarray:
    """Unit descriptors of ``places`` places, each seen several times with noise (like revisits)."""
    centres = rng.normal(size=(places, DIM))
    rows = centres[rng.integers(0, places, n)] + 0.3 * rng.normal(size=(n, DIM))
    return (rows / np.linalg.norm(rows, axis=1, keepdims=True)).astype(np.float32)


def keyframes(model, descriptors: np.ndarray, first_id: int = 0) -> list[PlaceRecord]:
    size = model.config.latent_size
    latent = np.zeros((model.config.latent_channels, size, size), dtype=np.float32)
    return [PlaceRecord(id=first_id + k, latent=latent, descriptor=d) for k, d in enumerate(descriptors)]


def detector_over(model, path, descriptors, index: IndexConfig) -> LoopDetector:
    database = PlaceDatabase(path)
    database.add_many(keyframes(model, descriptors))
    return LoopDetector(model, database, DetectionConfig(top_k=10, screen=0, verify=0, index=index))


def test_index_config_is_checked_and_nested_in_the_detection_config():
    for bad in ({"nlist": 0}, {"nprobe": 0}, {"nlist": 8, "nprobe": 9}, {"flat_max": 600, "nlist": 16}):
        with pytest.raises(ConfigError, match="IndexConfig"):
            IndexConfig(**bad)
    config = DetectionConfig.from_dict({"top_k": 5, "index": {"flat_max": 20_000}})
    assert config.index == IndexConfig(flat_max=20_000)
    assert DetectionConfig.from_dict(config.to_dict()) == config


def test_flat_below_the_threshold_then_an_inverted_file_on_add_and_on_reopen(model, tmp_path):
    rng = np.random.default_rng(0)
    descriptors = clustered(170, rng)
    policy = IndexConfig(flat_max=160, nlist=4, nprobe=2)
    detector = detector_over(model, tmp_path / "p.db", descriptors[:160], policy)
    assert isinstance(detector.index, faiss.IndexFlatIP) and detector.index.ntotal == 160
    for keyframe in keyframes(model, descriptors[160:], first_id=160):
        detector.add(keyframe)
    assert isinstance(detector.index, faiss.IndexIVFFlat) and detector.index.ntotal == 170
    assert detector.index.nlist == 4
    migrated, _ = detector.nearest_descriptors(descriptors[35], 170)
    assert migrated[0] == 35  # the migrated index holds the flat index's vectors in insertion order
    reopened = LoopDetector(model, detector.database, detector.config)
    assert isinstance(reopened.index, faiss.IndexIVFFlat) and reopened.index.ntotal == 170
    roomy = LoopDetector(model, detector.database, DetectionConfig(index=IndexConfig(flat_max=170, nlist=4, nprobe=2)))
    assert isinstance(roomy.index, faiss.IndexFlatIP)
    detector.database.close()


def test_the_inverted_file_honours_the_exclusion_window_and_is_exact_when_few_remain(model, tmp_path):
    rng = np.random.default_rng(1)
    descriptors = clustered(600, rng)
    detector = detector_over(model, tmp_path / "p.db", descriptors, IndexConfig(flat_max=100, nlist=2, nprobe=1))
    assert isinstance(detector.index, faiss.IndexIVFFlat)
    for eligible in (600, 599, 450, 101, 100, 37, 3):
        for query in descriptors[-5:]:
            found, scores = detector.nearest_descriptors(query, eligible)
            assert len(found) == min(10, eligible) and found.max() < eligible
            if eligible <= 100:  # exact: the brute-force top-k of the eligible keyframes
                truth = np.argsort(-(descriptors[:eligible] @ query), kind="stable")[: len(found)]
                assert set(found) == set(truth)
                np.testing.assert_allclose(scores, descriptors[found] @ query, atol=1e-5)
    query = keyframes(model, descriptors[-1:], first_id=-1)[0]
    matches = detector.query(query, exclude_recent=500)
    assert matches and all(m.candidate_id < 100 for m in matches)
    detector.database.close()


def test_recall_of_the_exact_search(model, tmp_path):
    rng = np.random.default_rng(2)
    descriptors = clustered(5000, rng)
    detector = detector_over(model, tmp_path / "p.db", descriptors, IndexConfig(flat_max=1300, nlist=32, nprobe=8))
    exact = faiss.IndexFlatIP(DIM)
    exact.add(descriptors)
    queries = descriptors[rng.integers(0, 5000, 200)] + 0.05 * rng.normal(size=(200, DIM)).astype(np.float32)
    queries /= np.linalg.norm(queries, axis=1, keepdims=True)  # revisits of stored places
    _, truth = exact.search(queries, 10)
    recall = np.mean(
        [len(set(detector.nearest_descriptors(q, 5000)[0]) & set(t)) / 10 for q, t in zip(queries, truth, strict=True)]
    )
    assert recall >= 0.99
    detector.database.close()
