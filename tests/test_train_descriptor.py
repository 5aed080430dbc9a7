"""The descriptor stage: a head trained on frozen weights, written beside the same backbone, resumable exactly."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from findernet.apps.train import run_train_descriptor
from findernet.errors import ConfigError
from findernet.models import load_model, weights_path
from findernet.train import DescriptorTrainConfig
from findernet.train import descriptor as stage
from test_train import one_thread, write_sequence  # noqa: F401 (one_thread: an autouse fixture)

TINY = DescriptorTrainConfig(steps=4, batch_size=4, negatives=2, val_every=2, val_exclusion=4, seed=3)


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("descriptor") / "seq")


def _run(sequence, out, config=TINY, resume=False, weights=None):
    return run_train_descriptor(
        weights=weights or weights_path("cpu"),
        sequences=[sequence],
        val=sequence,
        out=out,
        config=config,
        resume=resume,
        progress=False,
    )


def test_the_stage_adds_a_learned_head_to_the_same_backbone(sequence, tmp_path):
    result = _run(sequence, tmp_path / "out")
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    assert [row["step"] for row in report["metrics"]] == [2, 4]
    assert report["val_spectrum_descriptor"]["n_revisits"] == report["metrics"][-1]["n_revisits"] > 0
    assert "hand-made descriptor, same run" in result.summary()
    shipped, trained = load_model("cpu"), load_model("cpu", weights=tmp_path / "out" / "weights.safetensors")
    assert trained.config.descriptor == "learned" and trained.config.descriptor_dim == TINY.dim
    own = {k: v for k, v in trained.state_dict().items() if not k.startswith("descriptor_head.")}
    backbone = {k: v for k, v in shipped.state_dict().items() if not k.startswith("descriptor_head.")}
    assert own.keys() == backbone.keys()
    assert all(torch.equal(v, backbone[k]) for k, v in own.items())  # the backbone is frozen
    latents = torch.randn(3, 4, 50, 50)
    with torch.no_grad():
        descriptors = trained.global_descriptor(latents)
    assert descriptors.shape == (3, TINY.dim)
    assert torch.allclose(descriptors.norm(dim=1), torch.ones(3))


def test_a_resumed_run_ends_where_an_uninterrupted_one_does(sequence, tmp_path, monkeypatch):
    _run(sequence, tmp_path / "whole")
    step_loss = stage._step_loss

    def crash_at_step_3(head, miner, latents, config, mining, step):
        if step == 2:  # after the checkpoint at step 2
            raise KeyboardInterrupt
        return step_loss(head, miner, latents, config, mining, step)

    monkeypatch.setattr(stage, "_step_loss", crash_at_step_3)
    with pytest.raises(KeyboardInterrupt):
        _run(sequence, tmp_path / "cut")
    assert json.loads((tmp_path / "cut" / stage.STATE_FILE).read_text())["step"] == 2
    monkeypatch.setattr(stage, "_step_loss", step_loss)
    _run(sequence, tmp_path / "cut", resume=True)
    whole = load_model("cpu", weights=tmp_path / "whole" / "weights.safetensors").state_dict()
    cut = load_model("cpu", weights=tmp_path / "cut" / "weights.safetensors").state_dict()
    assert all(torch.allclose(whole[k], cut[k], atol=1e-6) for k in whole)


def test_resuming_with_other_settings_is_refused(sequence, tmp_path):
    _run(sequence, tmp_path / "out")
    state_path = tmp_path / "out" / stage.STATE_FILE
    state = json.loads(state_path.read_text())
    del state["config"]["negative_m"]  # a run from before the setting existed resumes with its default
    state_path.write_text(json.dumps(state))
    assert _run(sequence, tmp_path / "out", resume=True).report["metrics"] == state["metrics"]
    with pytest.raises(ConfigError, match="other settings"):
        _run(
            sequence,
            tmp_path / "out",
            config=DescriptorTrainConfig(**{**TINY.__dict__, "temperature": 0.1}),
            resume=True,
        )


def test_a_learned_head_is_replaced_and_the_backbone_kept(sequence, tmp_path):
    """The shipped weights carry a head: training again on them starts a new head on the same backbone."""
    first = tmp_path / "first" / "weights.safetensors"
    _run(sequence, tmp_path / "first")
    again = _run(
        sequence, tmp_path / "again", config=DescriptorTrainConfig(**{**TINY.__dict__, "seed": 4}), weights=first
    )
    old, new = (
        load_model("cpu", weights=first).state_dict(),
        load_model("cpu", weights=again.report["weights"]).state_dict(),
    )
    assert all(torch.equal(v, new[k]) for k, v in old.items() if not k.startswith("descriptor_head."))
    assert not all(torch.equal(v, new[k]) for k, v in old.items() if k.startswith("descriptor_head."))
    # the baseline is the hand-made descriptor of that backbone, whatever head the input had
    assert (
        again.report["val_spectrum_descriptor"]
        == json.loads((tmp_path / "first" / "report.json").read_text())["val_spectrum_descriptor"]
    )


@pytest.mark.parametrize(
    "bad",
    [
        {"steps": 0},
        {"batch_size": 1},
        {"temperature": 0.0},
        {"augment_sparsity": 1.0},
        {"negatives": -1},
        {"positive_m": 25.0},
    ],
)
def test_bad_settings_are_config_errors(bad):
    with pytest.raises(ConfigError):
        DescriptorTrainConfig(**bad)


def test_a_validation_drive_without_revisits_reports_no_recall(sequence, tmp_path):
    config = DescriptorTrainConfig(**{**TINY.__dict__, "steps": 2, "val_exclusion": 40})  # 28 frames: no revisit
    result = _run(sequence, tmp_path / "out", config=config)
    assert result.report["metrics"][-1]["recall_at_10"] is None
    assert "recall@1/10/50 n/a / n/a / n/a" in result.summary()


def test_descriptor_recall_counts_revisits_with_a_true_place_in_the_top_k():
    from findernet.eval.metrics import Exclusion, descriptor_recall

    positions = np.array([[0.0, 0, 0], [50, 0, 0], [100, 0, 0], [1, 0, 0], [99, 0, 0]])
    allowed = Exclusion(frames=0, past_only=True).allowed(np.arange(5))
    # query 3 (near 0) ranks 0 first; query 4 (near 2) ranks 1, then 0, then 2
    descriptors = np.eye(5)
    descriptors[3] = [1, 0, 0, 0, 0]
    descriptors[4] = [0.5, 0.8, 0.3, 0, 0]
    descriptors /= np.linalg.norm(descriptors, axis=1, keepdims=True)
    recall = descriptor_recall(descriptors, positions, allowed)
    assert recall == {"n_revisits": 2, "recall_at_1": 0.5, "recall_at_10": 1.0, "recall_at_50": 1.0}
    assert descriptor_recall(descriptors, positions * 100, allowed)["recall_at_1"] is None


def test_the_backbone_digest_follows_the_content_not_the_file(tmp_path):
    from findernet.models import save_weights

    model = load_model("cpu")
    first, second = save_weights(model, tmp_path / "a.safetensors"), save_weights(model, tmp_path / "b.safetensors")
    assert stage.backbone_digest(first) == stage.backbone_digest(second)
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    assert stage.backbone_digest(save_weights(model, tmp_path / "c.safetensors")) != stage.backbone_digest(first)
