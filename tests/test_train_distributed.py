"""``findernet train`` under torchrun: two gloo processes on loopback train what one process trains."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from dataclasses import asdict, replace

import pytest
from safetensors.torch import load_file

from findernet.distributed import Ranks, ranks_from_env
from findernet.errors import ConfigError
from findernet.train import TrainConfig, train
from test_train import write_sequence

# One epoch of random negatives, then one of hard negatives. A small lr: AdamW's first steps move every weight
# by about lr whatever its gradient's size, so float32 rounding in gradients that are zero in exact arithmetic
# (features.head.bias cancels in the difference layer) becomes a difference of up to ~0.2 lr (docs/models.md).
TWO = TrainConfig(
    epochs=1,
    batch_size=4,
    triplets_per_epoch=8,
    lr=2e-5,
    hard_after=1,
    hard_candidates=2,
    val_exclusion=4,
    val_max_frames=12,
    seed=1,
)
TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    return write_sequence(tmp_path_factory.mktemp("distributed") / "seq")


def torchrun(sequence, out, config: TrainConfig, resume: bool = False) -> None:
    """``torchrun --standalone --nproc-per-node 2 -m findernet.cli train ...`` (a free loopback port)."""
    flags = [  # switches (bool fields) are given bare, when on
        f"--{k.replace('_', '-')}" + ("" if isinstance(v, bool) else f"={v}")
        for k, v in asdict(config).items()
        if v is not False
    ]
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc-per-node",
        "2",
        "-m",
        "findernet.cli",
        "train",
        "--sequences",
        str(sequence),
        "--val",
        str(sequence),
        "--out",
        str(out),
        *flags,
        *(["--resume"] if resume else []),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]


def weight_difference(a, b) -> float:
    one, two = load_file(str(a / "checkpoint.safetensors")), load_file(str(b / "checkpoint.safetensors"))
    assert one.keys() == two.keys()
    return max(float((one[k] - two[k]).abs().max()) for k in one)


def losses(out) -> list[float]:
    return [float(row["loss"]) for row in csv.DictReader(open(out / "metrics.csv"))]


def test_two_processes_train_what_one_trains_and_resume(sequence, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    train([sequence], sequence, one, "cpu", TWO, progress=False)
    torchrun(sequence, two, TWO)
    assert weight_difference(one, two) <= TOLERANCE
    assert losses(two) == pytest.approx(losses(one), abs=1e-6)
    report = json.loads((two / "report.json").read_text())
    assert report["processes"] == 2 and report["epochs"] == 1 and 0.0 <= report["val_ap_p1"] <= 1.0
    assert sorted(p.name for p in (two / "cache").iterdir()) == sorted(p.name for p in (one / "cache").iterdir())

    longer = replace(TWO, epochs=2)  # resumed: each process loads rank 0's checkpoint, then hard negatives
    train([sequence], sequence, one, "cpu", longer, resume=True, progress=False)
    torchrun(sequence, two, longer, resume=True)
    assert weight_difference(one, two) <= TOLERANCE
    assert losses(two) == pytest.approx(losses(one), abs=1e-6)


def test_global_batch_is_shared_out_evenly():
    assert [Ranks(rank, 2).share(8) for rank in (0, 1)] == [slice(0, 4), slice(4, 8)]
    assert Ranks().share(3) == slice(0, 3)
    with pytest.raises(ConfigError, match="divisible by the number of processes"):
        Ranks(0, 3).share(8)


def test_launcher_environment():
    assert ranks_from_env({}) == Ranks()
    env = {"RANK": "1", "WORLD_SIZE": "2", "LOCAL_RANK": "1", "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "29500"}
    assert ranks_from_env(env) == Ranks(1, 2, 1)
    with pytest.raises(ConfigError, match="MASTER_ADDR"):
        ranks_from_env({"RANK": "0", "WORLD_SIZE": "2", "MASTER_PORT": "1"})
    with pytest.raises(ConfigError, match="RANK < WORLD_SIZE"):
        ranks_from_env({**env, "RANK": "2"})
