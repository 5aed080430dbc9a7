"""Runners of ``findernet experiment canonicalizer | dyt | bandwidth | multi-robot``: each runs its experiment of
``findernet.experiments``, writes report.json and its figure or table, and returns what the command prints."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from findernet.apps.output import RunResult, figure, write_report
from findernet.config import SubmapConfig
from findernet.detect import DetectionConfig
from findernet.eval.metrics import Exclusion
from findernet.experiments import bandwidth, canonicalizer, dyt, multi_robot
from findernet.models import FinderNet
from findernet.multirobot.keyframes import INTER_ROBOT_DETECTION


def run_canonicalizer(
    sequence,
    *,
    out,
    pairs: int = 100,
    max_deg: float = 60.0,
    seed: int = 0,
    progress: bool = True,
    use_gravity: bool = True,
) -> RunResult:
    """Roll/pitch error of coarse vs fine levelling: ``out``/report.json and canonicalizer_errors.png."""
    result = canonicalizer.run_canonicalizer_experiment(
        sequence, pairs, max_deg, seed=seed, progress=progress, use_gravity=use_gravity
    )
    r = result.report
    out = Path(out)
    files = [write_report(out, r), plot_canonicalizer(result.coarse, result.fine, out / "canonicalizer_errors.png")]
    lines = [
        f"{r['n']} pairs, rotations up to +-{r['max_deg']} deg, levelled on the {r['levelling']}: "
        "mean |error| roll / pitch",
        f"  coarse (RANSAC)       {r['coarse_roll_deg']:.3f} / {r['coarse_pitch_deg']:.3f} deg",
        f"  fine (least squares)  {r['fine_roll_deg']:.3f} / {r['fine_pitch_deg']:.3f} deg",
        "  seed paper            coarse 3.249 / 4.158, fine 1.260 / 1.352 deg",
        f"  fine median {r['fine_median_deg']:.3f} deg; {r['fine_over_30deg']} pairs over 30 deg (a wall taken for "
        f"ground); {r['not_levelled']} pairs not levelled (a scan refused), {r['ambiguous']} of them as ambiguous "
        f"(levelled anyway: {r['ambiguous_over_5deg']} over 5 deg, {r['ambiguous_over_30deg']} over 30 deg)",
        f"wrote {out}/report.json",
    ]
    return RunResult(r, lines, files)


def plot_canonicalizer(coarse: np.ndarray, fine: np.ndarray, path: Path) -> Path:
    """Histograms of the |roll| and |pitch| errors (deg) of both levelling stages, one panel each."""
    with figure(path, 1, 2, dpi=110, figsize=(9, 3.5), sharey=True) as (fig, axes):
        top = max(float(np.percentile(coarse, 99)), 0.5)
        bins = np.linspace(0, top, 30)
        for ax, column, name in zip(axes, (0, 1), ("roll", "pitch"), strict=True):
            ax.hist(coarse[:, column], bins=bins, alpha=0.6, label=f"coarse (mean {coarse[:, column].mean():.2f} deg)")
            ax.hist(fine[:, column], bins=bins, alpha=0.6, label=f"fine (mean {fine[:, column].mean():.2f} deg)")
            ax.set_xlabel(f"absolute {name} error (deg)")
            ax.legend()
        axes[0].set_ylabel("pairs")
        fig.suptitle(f"Canonicalizer ablation, {len(coarse)} pairs")
        fig.tight_layout()
    return path


def run_dyt(
    sequence,
    *,
    out,
    model: str = "cpu",
    weights=None,
    pairs: int = 100,
    synthetic: int = 20,
    max_distance: float = 4.0,
    exclusion: int = 50,
    seed: int = 0,
    device: str = "cpu",
    progress: bool = True,
) -> RunResult:
    """Yaw error of every DYT variant: ``out``/report.json and, with an example to draw, fig9_dyt.png."""
    out = Path(out)
    result = dyt.run_dyt_experiment(
        sequence,
        pairs,
        model=model,
        weights=weights,
        seed=seed,
        max_distance=max_distance,
        exclusion=exclusion,
        synthetic=synthetic,
        device=device,
        progress=progress,
    )
    r = result.report
    files = [write_report(out, r, indent=1)]
    if result.examples:
        files.append(plot_fig9(result.examples, out / "fig9_dyt.png"))
    lines = [f"{r['n']} pairs ({r['pairs']}), {r['n_synthetic']} known yaws; mean / p95 |yaw error| in deg:"]
    for variant, sets in r["variants"].items():
        line = "  ".join(f"{name} {s['mean_deg']:.2f} / {s['p95_deg']:.2f}" for name, s in sets.items() if s["n"])
        lines.append(f"  {variant:9s}{' (default)' if variant == r['default_variant'] else '          '}  {line}")
    lines += ["  seed paper: 3.12 deg mean", f"wrote {out}/report.json and fig9_dyt.png"]
    return RunResult(r, lines, files)


def plot_fig9(examples: list[dict], path: Path) -> Path:
    """Seed Fig 9: per example, latent A, latent B, A after the DYT (channel means, rows = +x), and each
    variant's response over yaw (the spectral one has twin peaks psi, psi + 180: phase correlation picks)."""
    with figure(path, len(examples), 4, dpi=90, figsize=(14, 3.2 * len(examples)), squeeze=False) as (fig, axes):
        for row, example in zip(axes, examples, strict=True):
            for ax, key, title in zip(
                row[:3], ("a", "b", "rotated"), ("latent A", "latent B", "A after DYT"), strict=True
            ):
                ax.imshow(example[key], cmap="magma", interpolation="nearest")
                ax.set_title(f"{title} ({example['label']})" if key == "a" else title, fontsize=9)
                ax.axis("off")
            for variant, response in example["responses"].items():
                angles = np.arange(len(response)) * 360.0 / len(response)
                row[3].plot(angles, response, lw=1, label=variant)
            row[3].axvline(np.degrees(example["truth"]) % 360, color="g", ls="--", label="truth")
            row[3].axvline(np.degrees(example["yaw"]) % 360, color="r", ls=":", label="DYT estimate")
            row[3].set_xlabel("yaw (deg)")
            row[3].set_title("DYT response (softmax over yaw bins)", fontsize=9)
            row[3].legend(fontsize=8)
        fig.tight_layout()
    return path


def run_bandwidth(
    sequence,
    model: FinderNet,
    *,
    out,
    weights: str,
    scans: int = 100,
    bits: int = 8,
    bits_sweep=(8, 6, 4, 3, 2),
    budget: int = 2048,
    ap_sequence=None,
    ap_stride: int = 1,
    ap_max_frames: int | None = None,
    exclusion: Exclusion = Exclusion(),
    top_k: int = 5,
) -> RunResult:
    """Bytes per keyframe of each representation and the wire latent's P1 AP: ``out``/report.json and table.md."""
    report = bandwidth.run_bandwidth(
        sequence,
        model,
        scans,
        bits,
        bits_sweep,
        ap_sequence,
        ap_stride,
        ap_max_frames,
        exclusion,
        top_k,
        weights,
        budget,
    )
    return _with_markdown(report, bandwidth.markdown_table(report), Path(out), "table.md")


def run_multi_robot(
    database,
    queries,
    model: FinderNet,
    *,
    out,
    weights: str,
    bits: int = 8,
    detection: DetectionConfig = INTER_ROBOT_DETECTION,
    stride: int = 1,
    max_frames: int | None = None,
    dyt_prior: bool = True,
    submap: SubmapConfig = SubmapConfig(),
    distractors: tuple = (),
) -> RunResult:
    """Robot B's queries against robot A's database through the wire: ``out``/report.json and summary.md."""
    report = multi_robot.run_multi_robot(
        database,
        queries,
        model,
        bits,
        detection,
        stride,
        max_frames,
        dyt_prior=dyt_prior,
        weights=weights,
        submap=submap,
        distractors=distractors,
    )
    return _with_markdown(report, multi_robot.markdown_summary(report), Path(out), "summary.md")


def _with_markdown(report: dict, markdown: str, out: Path, name: str) -> RunResult:
    """report.json and the markdown beside it; the lines print the markdown, a blank line and what was written."""
    files = [write_report(out, report), out / name]
    files[1].write_text(markdown)
    return RunResult(report, [*markdown.splitlines(), "", f"wrote {out}/report.json and {name}"], files)
