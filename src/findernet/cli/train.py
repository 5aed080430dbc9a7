"""``findernet train`` (flags generated from TrainConfig's fields) and ``findernet recipe`` (the shipped weights)."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from findernet.cli.options import (
    MODELS,
    add_config_options,
    add_device,
    add_out,
    add_submap,
    config_from_options,
    number,
    submap_config,
)
from findernet.errors import ConfigError
from findernet.train import DescriptorTrainConfig, TrainConfig, TrainingSource

_DESCRIPTOR_HELP = {
    "steps": "training steps (default %(default)s)",
    "batch_size": "anchors per step, each with a positive (default %(default)s)",
    "negatives": "far scans of the anchor's own sequence per anchor (default %(default)s)",
    "temperature": "InfoNCE temperature (default %(default)s)",
    "lr": "peak learning rate of the one-cycle schedule (default %(default)s)",
    "weight_decay": "AdamW weight decay (default %(default)s)",
    "sectors": "angle bins of the head's polar images (default %(default)s)",
    "rings": "ring bins of the head's polar images (default %(default)s)",
    "width": "channels of the head's first convolution (default %(default)s)",
    "dim": "descriptor size (default %(default)s)",
    "augmented_copies": "occluded / sparsified copies of each training DEM (default %(default)s)",
    "augment_occlusion": "probability that a copy loses a random 30-120 deg sector (default %(default)s)",
    "augment_sparsity": "a copy loses a uniform random share below this of its cells (default %(default)s)",
    "val_every": "steps between validations and checkpoints (default %(default)s)",
    "val_exclusion": "frames excluded before a validation query (default %(default)s)",
    "positive_m": "m: a positive lies closer to its anchor than this (default %(default)s)",
    "negative_m": "m: a negative lies farther from its anchor than this (default %(default)s)",
    "seed": "random seed of the head and of every draw (default %(default)s)",
}


def register(commands, experiment, evaluate):
    p = commands.add_parser(
        "train",
        help="train FinderNet on sequences with poses (triplet + reconstruction loss)",
        description="Triplets from ground-truth poses (positive < 3 m, negative > 20 m), "
        "AdamW, per-epoch protocol-1 AP on --val, resumable checkpoints in --out.",
    )
    add_train_arguments(p)
    p.set_defaults(func=_run_train)

    p = commands.add_parser(
        "train-descriptor",
        help="train the learned global descriptor on trained weights (backbone frozen)",
        description="A yaw-invariant descriptor head on the latents of --weights (docs/models.md): InfoNCE over "
        "positives < 3 m and negatives > 20 m of the training sequences, candidate recall@1/10/50 on --val every "
        "--val-every steps, resumable; writes OUT/weights.safetensors (the same backbone with the head).",
    )
    p.add_argument(
        "--weights",
        type=Path,
        required=True,
        help="trained weights (safetensors) whose backbone gets the head (a head they carry is replaced)",
    )
    add_sources(p)
    p.add_argument("--val", type=Path, required=True, help="held-out sequence for the candidate recall")
    p.add_argument("--model", choices=MODELS, default="cpu", help="model configuration of --weights")
    add_out(p, help="output folder (weights, checkpoints, DEM cache, report)")
    p.add_argument("--resume", action="store_true", help="continue from OUT/descriptor_state.json")
    add_config_options(p, DescriptorTrainConfig, _DESCRIPTOR_HELP)
    p.set_defaults(func=_run_train_descriptor)

    p = commands.add_parser(
        "recipe",
        help="regenerate the shipped weights (simulate, train)",
        description="Simulate the recipe's sequences, train each model configuration (cpu: then its learned "
        "descriptor head; resumable: rerunning continues) and install its weights and model card "
        "(docs/models.md).",
    )
    p.add_argument("--out", type=Path, required=True, help="work folder (data, checkpoints, metrics)")
    p.add_argument("--data", type=Path, help="where the simulated sequences live (default OUT/data)")
    p.add_argument(
        "--models",
        nargs="+",
        choices=MODELS,
        default=list(MODELS),
        help="model configurations to regenerate (default: all)",
    )
    p.add_argument("--epochs", type=int, help="override the recipe's epochs")
    add_device(p)
    p.add_argument("--install", type=Path, help="where to write the weights (default: the package)")
    p.add_argument(
        "--platforms",
        action="store_true",
        help="add the walking, handheld and drone-submap sequences (RECIPE_PLATFORM_SEQUENCES, issue #16) to the "
        "corpus: the candidate docs/models.md measures, not the shipped weights (give --install elsewhere)",
    )
    p.set_defaults(func=_run_recipe)


def add_train_arguments(parser) -> None:
    """The ``findernet train`` flags: the run's inputs and outputs, then one flag per TrainConfig field."""
    add_sources(parser)
    parser.add_argument("--val", type=Path, help="held-out sequence for the per-epoch protocol-1 AP")
    parser.add_argument("--model", choices=MODELS, default="cpu", help="model configuration")
    add_out(parser, help="output folder (checkpoints, metrics, cache)")
    parser.add_argument("--resume", action="store_true", help="continue from DIR/state.json")
    parser.add_argument("--device", default="cpu", help="torch device (cpu, cuda)")
    parser.add_argument("--init", type=Path, help="start from these weights (safetensors) instead of random")
    switches = {
        "augment_rotation": "rotate anchors by a random yaw (ablation: the method claims it is not needed)",
        "distance_only": "train only the distance head (FeatureNet + distance CNN) of the --init weights on their "
        "frozen latents: the descriptor head, decoder offset and closure stay valid",
    }
    defaults = TrainConfig()
    for f in fields(TrainConfig):
        default = getattr(defaults, f.name)
        if isinstance(default, bool):  # a switch: off unless given
            parser.add_argument(
                "--" + f.name.replace("_", "-"), action="store_true", default=None, help=switches[f.name]
            )
            continue
        parser.add_argument(
            "--" + f.name.replace("_", "-"),
            dest=f.name,
            type=number() if isinstance(default, float) else type(default),
            default=None,
            help=f"default {default}",
        )


def add_sources(parser) -> None:
    """--sequences (a DEM per scan) and --submap-sequences (a DEM per submap keyframe, as drones are detected)."""
    parser.add_argument(
        "--sequences", nargs="+", type=Path, required=True, help="training sequence folders (a DEM per scan)"
    )
    parser.add_argument(
        "--submap-sequences",
        nargs="+",
        type=Path,
        default=[],
        help="more training sequence folders, whose DEMs are submap keyframes made as the --submap-* options say "
        "(e.g. drone flights: --submap-scans 20 --submap-step 2 --submap-centred)",
    )
    add_submap(parser, drift=True)


def training_sources(args) -> list[TrainingSource]:
    """The folders of --sequences as single scans, those of --submap-sequences as the --submap-* keyframes."""
    submap = submap_config(args)
    if args.submap_sequences and submap.scans == 1:
        raise ConfigError("--submap-sequences needs --submap-scans of 2 or more")
    if submap.scans > 1 and not args.submap_sequences:
        raise ConfigError("--submap-scans applies to --submap-sequences; give those folders")
    return [TrainingSource.of(p) for p in args.sequences] + [TrainingSource(p, submap) for p in args.submap_sequences]


def train_config(args) -> TrainConfig:
    """The TrainConfig of the flags given (the others keep their defaults)."""
    return TrainConfig.from_dict(
        {f.name: getattr(args, f.name) for f in fields(TrainConfig) if getattr(args, f.name, None) is not None}
    )


def _run_train(args):
    from findernet.apps.train import run_train

    result = run_train(
        sequences=training_sources(args),
        val=args.val,
        out=args.out,
        model=args.model,
        config=train_config(args),
        device=args.device,
        resume=args.resume,
        init=args.init,
    )
    if result.lines:  # rank 0 of a torchrun launch reports, the other processes stay quiet
        print(result.summary())


def _run_train_descriptor(args):
    from findernet.apps.train import run_train_descriptor

    result = run_train_descriptor(
        weights=args.weights,
        sequences=training_sources(args),
        val=args.val,
        out=args.out,
        model=args.model,
        config=config_from_options(DescriptorTrainConfig, args, _DESCRIPTOR_HELP),
        resume=args.resume,
    )
    print(result.summary())


def _run_recipe(args):
    from findernet.apps.train import run_recipe

    result = run_recipe(
        out=args.out,
        data=args.data,
        models=args.models,
        epochs=args.epochs,
        device=args.device,
        install=args.install,
        platforms=args.platforms,
    )
    print(result.summary())
