"""The ``findernet`` command line: one module per command group, each a parser and a few lines that call a runner.

Every command takes ``--config FILE`` (YAML or TOML: its options, as written into every output folder's
config.yaml) and ``--threads N``; flags given on the command line win over the file.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from findernet.cli import close, convert, dem, demo, detect, evaluate, experiments, fleet, simulate, slam, train
from findernet.cli.options import COUNT, OUTPUT_OPTIONS, check_output
from findernet.cli.settings import apply_config_file, effective_options, runnable_commands, write_effective_config
from findernet.errors import FinderNetError
from findernet.runtime import __version__, limit_threads

# Modules with ``register(commands, experiment_commands, eval_commands)``, in the order of ``--help``.
COMMAND_MODULES = [demo, dem, detect, slam, convert, simulate, close, evaluate, experiments, fleet, train]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="findernet",
        description="LiDAR loop detection and closure (FinderNet) on a CPU. "
        "Run 'findernet demo' for an end-to-end example, or 'findernet COMMAND --help'.",
    )
    parser.add_argument("--version", action="version", version=f"findernet {__version__}")
    _add_common(parser, None)
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    experiment = commands.add_parser("experiment", help="rerun one of the paper's experiments")
    experiment_commands = experiment.add_subparsers(dest="experiment", metavar="EXPERIMENT", required=True)
    evaluate = commands.add_parser("eval", help="evaluate detection or closure on a sequence, or the whole suite")
    eval_commands = evaluate.add_subparsers(dest="evaluation", metavar="WHAT", required=True)
    for module in COMMAND_MODULES:
        module.register(commands, experiment_commands, eval_commands)
    for words, command in runnable_commands(parser):
        _add_common(command, argparse.SUPPRESS)
        command.set_defaults(command_words=words)
    return parser


def _add_common(parser, default) -> None:
    """--threads and --config, accepted before the command and after it (after it wins: a sub-command's value
    replaces the top level's, so only the top level has a default)."""
    parser.add_argument(
        "--threads",
        type=COUNT,
        default=default,
        help="CPU threads of torch, FAISS and BLAS (default $FINDERNET_THREADS or 1; 1 is fastest on a busy machine)",
    )
    parser.add_argument(
        "--config",
        dest="config_file",
        type=Path,
        default=default,
        metavar="FILE",
        help="options from a YAML or TOML file, e.g. the config.yaml of an earlier run (flags given "
        "here win); the model is chosen with --model",
    )


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        apply_config_file(parser, argv)
        args = parser.parse_args(argv)
        if not hasattr(args, "func"):
            parser.print_help()
            return 1
        _check_outputs(args)
        limit_threads(args.threads)
        try:
            result = args.func(args)
        finally:  # the options of any run that wrote something, finished or not
            write_effective_config(args, effective_options(args))
    except FinderNetError as exc:
        print(f"findernet: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:
        print(f"findernet: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("findernet: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # a library's own failure: one line, the traceback only on request
        if os.environ.get("FINDERNET_TRACEBACK"):
            raise
        print(
            f"findernet: error: unexpected {type(exc).__name__}: {exc} (a bug: please report it; "
            "FINDERNET_TRACEBACK=1 shows the traceback)",
            file=sys.stderr,
        )
        return 3
    return int(result or 0)


def _check_outputs(args) -> None:
    """Every output path given is writable as what it must be, and --rerun's SDK installed, before any work starts."""
    for dest, kind in OUTPUT_OPTIONS.items():
        path = getattr(args, dest, None)
        if isinstance(path, Path):
            kind = getattr(args, "out_kind", kind) if dest == "out" else kind
            check_output(path, kind, "--" + dest)
    if getattr(args, "rerun", None) is not None:
        from findernet.viewer import require_rerun

        require_rerun()
