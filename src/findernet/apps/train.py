"""The ``findernet train`` and ``findernet recipe`` runners: training with its per-epoch curves and report, and the
recipe that simulates its data, trains each configuration and installs the weights with their model cards."""

from __future__ import annotations

import json
import shutil
from collections.abc import Sequence
from pathlib import Path

from findernet.apps.output import RunResult, figure, write_report
from findernet.eval.metrics import RECALL_AT
from findernet.train import (
    RECIPE_DESCRIPTOR,
    RECIPE_HALF,
    RECIPE_TRAINING,
    WEIGHTS_FILE,
    DescriptorTrainConfig,
    TrainConfig,
    TrainingSource,
    calibrate_decoder,
    calibrate_threshold,
    model_card,
    recipe_data,
    train,
    train_descriptor,
)

CURVES_FILE = "curves.png"


def plot_curves(rows: list[dict], path: Path) -> Path:
    """Training losses and validation AP / Recall@1 per epoch, side by side."""
    epochs = [r["epoch"] for r in rows]
    with figure(path, 1, 2, dpi=100, figsize=(10, 4)) as (fig, (left, right)):
        for key in ("loss", "triplet_loss", "recon_loss"):
            left.plot(epochs, [r[key] for r in rows], marker="o", label=key)
        left.set_xlabel("epoch")
        left.set_ylabel("training loss")
        left.legend()
        right.plot(epochs, [r["val_ap_p1"] for r in rows], marker="o", label="AP (P1)")
        right.plot(epochs, [r["val_recall_at_1"] for r in rows], marker="s", label="Recall@1")
        right.set_xlabel("epoch")
        right.set_ylim(0, 1)
        right.set_title("validation")
        right.legend()
        fig.tight_layout()
    return path


def _epoch_writer(out: Path, progress: bool):
    """The ``on_epoch`` of a run into ``out``: the epoch's line (with progress) and curves.png so far."""

    def on_epoch(rows: list[dict]) -> None:
        row = rows[-1]
        if progress:
            print(
                f"epoch {row['epoch']}: loss {row['loss']:.4f} (triplet {row['triplet_loss']:.4f}, recon "
                f"{row['recon_loss']:.5f}), val AP(P1) {row['val_ap_p1']:.3f}, R@1 {row['val_recall_at_1']:.3f}"
            )
        plot_curves(rows, out / CURVES_FILE)

    return on_epoch


def run_train(
    *,
    sequences: Sequence[Path | TrainingSource],
    val: Path | None,
    out: Path,
    model: str = "cpu",
    config: TrainConfig = TrainConfig(),
    device: str = "cpu",
    resume: bool = False,
    init: Path | None = None,
    progress: bool = True,
) -> RunResult:
    """Train (or resume) into ``out``; rank 0 of a torchrun launch alone writes report.json and reports it."""
    from findernet.distributed import ranks_from_env

    out = Path(out)
    report = train(
        sequences,
        val,
        out,
        model,
        config,
        device=device,
        resume=resume,
        progress=progress,
        init_weights=init,
        on_epoch=_epoch_writer(out, progress),
    )
    if not ranks_from_env().main:
        return RunResult(report)
    path = write_report(out, report, indent=1)
    line = f"wrote {out}/{WEIGHTS_FILE}, metrics.csv, curves.png, report.json (val AP(P1) {report['val_ap_p1']})"
    return RunResult(report, [line], [out / WEIGHTS_FILE, out / "metrics.csv", out / CURVES_FILE, path])


def run_train_descriptor(
    *,
    weights: Path,
    sequences: Sequence[Path | TrainingSource],
    val: Path,
    out: Path,
    model: str = "cpu",
    config: DescriptorTrainConfig = DescriptorTrainConfig(),
    resume: bool = False,
    progress: bool = True,
) -> RunResult:
    """Train the descriptor head on ``weights`` into ``out`` (resumable) and write its report.json."""
    out = Path(out)
    report = train_descriptor(weights, sequences, val, out, model, config, resume=resume, progress=progress)
    path = write_report(out, report, indent=1)

    def recalls(row: dict) -> str:  # n/a where the validation sequence has no revisit
        return " / ".join("n/a" if row[f"recall_at_{k}"] is None else f"{row[f'recall_at_{k}']:.3f}" for k in RECALL_AT)

    final, spectrum = report["metrics"][-1], report["val_spectrum_descriptor"]
    line = (
        f"wrote {report['weights']} and report.json; val candidate recall@1/10/50 {recalls(final)} "
        f"(hand-made descriptor, same run: {recalls(spectrum)})"
    )
    return RunResult(report, [line], [Path(report["weights"]), path])


def run_recipe(
    *,
    out: Path,
    data: Path | None = None,
    models: Sequence[str] = ("cpu", "paper"),
    epochs: int | None = None,
    device: str = "cpu",
    install: Path | None = None,
    platforms: bool = False,
) -> RunResult:
    """Simulate, train each configuration (resumable), and install weights + model cards into ``install``
    (default: the package's findernet/weights); the report holds the cards by configuration. ``platforms``: the
    corpus with RECIPE_PLATFORM_SEQUENCES added (issue #16's candidate, not the shipped weights)."""
    import torch

    from findernet.models import WEIGHTS_DIR, FinderNet, ModelConfig, load_model, load_weights, save_weights

    out = Path(out)
    train_folders, val_folder, calibration = recipe_data(Path(data) if data else out / "data", platforms)
    install = Path(install) if install else WEIGHTS_DIR
    cards, lines, files = {}, [], []
    for name in models:
        config = RECIPE_TRAINING[name]
        if epochs:
            config = TrainConfig.from_dict({**config.to_dict(), "epochs": epochs})
        report = run_train(
            sequences=train_folders,
            val=val_folder,
            out=out / name,
            model=name,
            config=config,
            device=device,
            resume=True,
        ).report
        model = load_weights(FinderNet(ModelConfig.named(name)), out / name / WEIGHTS_FILE)
        model.config = calibrate_decoder(model, val_folder, out / name / "cache")
        descriptor = None
        if name in RECIPE_DESCRIPTOR:
            backbone = save_weights(model, out / name / "backbone.safetensors")
            descriptor = train_descriptor(
                backbone,
                train_folders,
                val_folder,
                out / name / "descriptor",
                name,
                RECIPE_DESCRIPTOR[name],
                cache_dir=out / name / "cache",
                resume=True,
            )
            model = load_model(name, weights=descriptor["weights"])
        weights = save_weights(model, install / f"{name}.safetensors", half=RECIPE_HALF[name])
        weights.chmod(0o644)  # safetensors writes owner-only files; the package's data must be readable
        command = f"findernet recipe --out {out} --threads {torch.get_num_threads()}" + " --platforms" * platforms
        threshold = calibrate_threshold(weights, [val_folder, *calibration], model=name)
        card_config = model.config.to_dict()
        cards[name] = model_card(
            name, report, RECIPE_HALF[name], command, card_config, threshold, descriptor, platforms
        )
        card = install / f"{name}.json"
        card.write_text(json.dumps(cards[name], indent=1))
        curves = shutil.copy(out / name / CURVES_FILE, out / f"{name}_curves.png")
        files += [weights, card, Path(curves)]
        lines.append(f"installed {weights} ({weights.stat().st_size / 1e6:.1f} MB) and {name}.json")
    return RunResult(cards, lines, files)
