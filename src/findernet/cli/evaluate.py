"""``findernet eval detection``, ``eval closure``, ``eval suite`` and ``experiment six-dof``."""

from __future__ import annotations

from pathlib import Path

from findernet.cli.options import (
    COUNT,
    METRES,
    NON_NEGATIVE,
    SECONDS,
    add_gravity,
    add_model,
    add_precision,
    add_submap,
    submap_config,
)


def register(commands, experiment, evaluate):
    _add_eval_detection(evaluate)
    _add_six_dof(experiment)
    _add_eval_closure(evaluate)
    _add_eval_suite(evaluate)


def _add_detection_arguments(p):
    """Flags shared by 'eval detection' and 'experiment six-dof'."""
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder with poses")
    p.add_argument(
        "--methods",
        default="findernet,scancontext,scancontext-levelled,m2dp",
        help="comma-separated methods: findernet, findernet-network (without the DEM verification), "
        "scancontext (as its authors' released code: mean-height ring key, sector-key shift window), "
        "scancontext-paper (occupancy ring key, every shift), scancontext-levelled, m2dp",
    )
    p.add_argument(
        "--exclusion",
        type=NON_NEGATIVE,
        default=50,
        help="a query may not match scans within this many frames of it (default 50)",
    )
    p.add_argument(
        "--exclusion-seconds", type=SECONDS, default=None, help="exclude by time instead (e.g. 30; needs times.txt)"
    )
    p.add_argument("--past-only", action="store_true", help="match only earlier scans (online SLAM setting)")
    p.add_argument("--stride", type=COUNT, default=1, help="use every K-th scan (default 1)")
    p.add_argument("--max-frames", type=COUNT, default=None, help="use at most N scans (after --stride)")
    p.add_argument(
        "--candidates",
        type=COUNT,
        default=10,
        help="candidates pre-selected per query by ring key / global descriptor (default 10)",
    )
    p.add_argument(
        "--screen",
        type=NON_NEGATIVE,
        default=None,
        help="FinderNet: descriptor candidates screened by the DYT's coarse stage down to --candidates "
        "(default: the detector's, 30; 0 = none)",
    )
    add_model(p)
    add_precision(p)
    p.add_argument("--device", default="cpu", help="torch device for FinderNet (default cpu)")
    p.add_argument(
        "--p2-max-pairs",
        type=NON_NEGATIVE,
        default=5_000_000,
        help="compute a baseline's P2 (full distance matrix) only up to this many pairs",
    )
    p.add_argument(
        "--p2-max-model-pairs",
        type=NON_NEGATIVE,
        default=20000,
        help="compute FinderNet's P2 (all pairs, one network pass each) only up to this many pairs",
    )
    add_gravity(p)
    p.add_argument("--out", type=Path, required=True, help="output folder for report.json and the plot")


def _detection_setup(args) -> dict:
    """The runner options 'eval detection' and 'experiment six-dof' share."""
    from findernet.eval.methods import MethodOptions
    from findernet.eval.metrics import Exclusion

    exclusion = Exclusion(frames=args.exclusion, seconds=args.exclusion_seconds, past_only=args.past_only)
    options = MethodOptions(
        model=args.model,
        weights=args.weights,
        device=args.device,
        precision=args.precision,
        candidates=args.candidates,
        screen=args.screen,
        max_p2_pairs=args.p2_max_pairs,
        max_p2_model_pairs=args.p2_max_model_pairs,
    )
    return {
        "sequence": args.sequence,
        "out": args.out,
        "methods": args.methods,
        "exclusion": exclusion,
        "stride": args.stride,
        "max_frames": args.max_frames,
        "options": options,
        "use_gravity": args.gravity,
    }


def _add_eval_detection(evaluate):
    p = evaluate.add_parser("detection", help="loop detection: P1, P2, LoGG3D-Net, Recall@1 (docs/evaluation.md)")
    _add_detection_arguments(p)
    add_submap(p, drift=True)
    p.set_defaults(func=_run_eval_detection)


def _run_eval_detection(args):
    from findernet.apps.evaluation import run_detection

    print(run_detection(**_detection_setup(args), submap=submap_config(args)).summary())


def _add_six_dof(experiment):
    p = experiment.add_parser("six-dof", help="detection under random roll/pitch (+-L) and yaw (seed 7.6, Fig 11)")
    _add_detection_arguments(p)
    p.add_argument("--levels", default="0,10,20,30,40,50,60", help="roll/pitch levels L in degrees")
    p.add_argument("--seed", type=int, default=0, help="seed of the rotations (the same for every method)")
    p.set_defaults(func=_run_six_dof)


def _run_six_dof(args):
    from findernet.apps.evaluation import run_six_dof

    print(run_six_dof(levels=args.levels, seed=args.seed, **_detection_setup(args)).summary())


def add_closure_model(p):
    """--model none|cpu|paper, --weights, --grid and --device of the closure commands ('close', 'eval closure')."""
    p.add_argument(
        "--model",
        choices=["none", "cpu", "paper"],
        default="none",
        help="none (default): register the raw DEMs, yaw by Fourier-Mellin; cpu | paper: the shipped "
        "weights, the DYT's yaw and the autoencoder's decoded DEMs (seed 7.5.3)",
    )
    p.add_argument("--weights", type=Path, default=None, help="safetensors weights instead of the shipped ones")
    p.add_argument(
        "--grid",
        choices=["cpu", "paper"],
        default="cpu",
        help="DEM grid without a model: cpu = 200 x 200 at 0.25 m (default), paper = 500 x 500 at 0.1 m",
    )
    p.add_argument("--device", default="cpu", help="torch device of the model (default cpu)")


def closure_model_and_grid(args):
    """(model or None, DEM grid) of the closure commands' --model, --weights, --grid and --device."""
    from findernet.eval.closure import closure_model

    return closure_model(args.model, device=args.device, weights=args.weights, grid=args.grid)


def _add_eval_closure(evaluate):
    p = evaluate.add_parser(
        "closure",
        help="closure accuracy on every ground-truth loop pair < 4 m of a sequence",
        description="For all pairs closer than --max-distance outside the exclusion window: relative pose by "
        "DEM registration alone and after GICP, against the ground truth. Success = translation < 2 m and "
        "rotation < 5 deg; mean errors over successful and over all pairs; results per revisit heading "
        "(same, orthogonal, opposite). Writes report.json, pairs.json and closure_errors.png to --out.",
    )
    p.add_argument("--sequence", type=Path, required=True, help="KITTI-layout sequence folder with poses")
    p.add_argument("--out", type=Path, default=Path("closure-eval"), help="output folder (default closure-eval)")
    p.add_argument("--max-pairs", type=COUNT, default=None, help="evaluate at most N pairs (seeded uniform draw)")
    p.add_argument("--max-distance", type=METRES, default=4.0, help="loop pairs closer than this, m (default 4)")
    p.add_argument("--exclusion", type=NON_NEGATIVE, default=50, help="skip pairs within N frames (default 50)")
    p.add_argument(
        "--exclusion-seconds",
        type=SECONDS,
        default=None,
        help="skip pairs within this many seconds instead of frames (needs times.txt)",
    )
    p.add_argument(
        "--negatives",
        type=NON_NEGATIVE,
        default=100,
        help="also close N random pairs > 20 m apart and report how often verification accepts "
        "them (default 100; 0 = skip)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the --max-pairs and --negatives draws (default 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_closure_model(p)
    p.set_defaults(func=_run_eval_closure)


def _run_eval_closure(args):
    from findernet.apps.evaluation import run_closure
    from findernet.eval.metrics import Exclusion

    model, grid = closure_model_and_grid(args)
    result = run_closure(
        sequence=args.sequence,
        out=args.out,
        model=model,
        grid=grid,
        model_name=args.model,
        weights=args.weights,
        exclusion=Exclusion(args.exclusion, args.exclusion_seconds),
        max_distance=args.max_distance,
        max_pairs=args.max_pairs,
        seed=args.seed,
        negatives=args.negatives,
        progress=not args.quiet,
    )
    print(result.summary())


def _add_eval_suite(evaluate):
    p = evaluate.add_parser(
        "suite",
        help="the generalization suite: real NCLT / KITTI and held-out simulated sets, one table",
        description="Detection (P1/P2: FinderNet, the network alone, Scan Context as its authors' code does it, "
        "levelled Scan Context, M2DP; recall of the candidate stage), the canonicalizer (+-60 deg), DYT and "
        "closure on sets the shipped weights were never trained on and no setting was chosen on: "
        "nclt_keyframes and kitti00_head from --data (skipped when absent) and the held-out simulated sets "
        "(findernet.eval.heldout, generated under OUT/sequences on first use, 5-20 s each). Writes "
        "OUT/report.json, OUT/suite.md and each task's report under OUT/SET/TASK; a rerun keeps finished tasks.",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument(
        "--small",
        action="store_true",
        help="the tiny held-out sets instead of the full ones (about a minute in all, plus the real sets)",
    )
    p.add_argument("--sets", default=None, help="comma-separated set names (default: all of the chosen suite)")
    p.add_argument(
        "--data",
        type=Path,
        default=None,
        help="folder holding nclt_keyframes/ and kitti00_head/ (default: ../shared/data beside the checkout)",
    )
    p.add_argument(
        "--pairs", type=COUNT, default=100, help="pairs for the canonicalizer, DYT and closure (default 100)"
    )
    add_model(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_run_eval_suite)


def _run_eval_suite(args):
    from findernet.apps import suite

    result = suite.run(
        out=args.out,
        sets=suite.choose_sets(args.small, args.sets),
        data_root=args.data,
        model=args.model,
        weights=args.weights,
        pairs=args.pairs,
        progress=not args.quiet,
    )
    print(result.summary())
