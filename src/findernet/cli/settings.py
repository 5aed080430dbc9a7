"""Config files: ``--config FILE`` (YAML or TOML) fills a command's options, and every run writes the options it
ran with into its output folder as config.yaml, which ``--config`` takes back to repeat the run."""

from __future__ import annotations

import argparse
import tomllib
from pathlib import Path

from findernet.errors import ConfigError

# Namespace entries that are wiring, not options.
INTERNAL = {"func", "command", "experiment", "evaluation", "command_words", "out_kind", "config_file"}


def runnable_commands(parser) -> list[tuple[list[str], argparse.ArgumentParser]]:
    """(words, parser) of every runnable sub-command, e.g. (["eval", "closure"], its parser)."""
    found = []

    def walk(node, words):
        subparsers = [a for a in node._actions if isinstance(a, argparse._SubParsersAction)]
        if not subparsers:
            found.append((words, node))
            return
        for name, child in subparsers[0].choices.items():
            walk(child, [*words, name])

    walk(parser, [])
    return found


def load_config_file(path: Path) -> dict:
    """The mapping in a YAML (.yaml / .yml) or TOML (.toml) file; ConfigError for anything else."""
    import yaml

    if not path.is_file():
        hint = f"; the model is chosen with --model {path}" if str(path) in ("cpu", "paper") else ""
        raise ConfigError(f"--config {path}: no such file (--config takes a YAML or TOML file{hint})")
    text = path.read_text(encoding="utf-8")
    try:
        values = tomllib.loads(text) if path.suffix.lower() == ".toml" else yaml.safe_load(text)
    except (yaml.YAMLError, tomllib.TOMLDecodeError) as exc:
        kind = "TOML" if path.suffix.lower() == ".toml" else "YAML"
        raise ConfigError(f"--config {path}: not valid {kind}: {' '.join(str(exc).split())}") from exc
    if not isinstance(values, dict):
        raise ConfigError(f"--config {path}: expected a mapping of option names to values")
    return values


def _config_path(argv: list[str]) -> Path | None:
    found = None
    for k, word in enumerate(argv):
        if word == "--config" and k + 1 < len(argv):
            found = Path(argv[k + 1])
        elif word.startswith("--config="):
            found = Path(word.split("=", 1)[1])
    return found


def _command(parser, argv: list[str]) -> tuple[list[str], argparse.ArgumentParser]:
    """The sub-command named by the leading words of ``argv`` (after any top-level options)."""
    words = [w for w in argv if not w.startswith("-")]
    for names, command in sorted(runnable_commands(parser), key=lambda item: -len(item[0])):
        if any(words[k : k + len(names)] == names for k in range(min(len(words), 3))):
            return names, command
    raise ConfigError("--config: name the command it is for, e.g. 'findernet detect --config FILE'")


def apply_config_file(parser, argv: list[str]) -> None:
    """Make the options of the ``--config`` file (if any) the defaults of the command ``argv`` runs."""
    path = _config_path(argv)
    if path is None:
        return
    values = load_config_file(path)
    words, command = _command(parser, argv)
    if "options" in values:  # a config.yaml as runs write it
        if values.get("command", " ".join(words)) != " ".join(words):
            raise ConfigError(
                f"--config {path}: written by 'findernet {values['command']}', not 'findernet {' '.join(words)}'"
            )
        values = values["options"] or {}
    actions = {a.dest: a for a in command._actions if a.dest not in INTERNAL | {"help"}}
    for key, value in values.items():
        action = actions.get(str(key).replace("-", "_"))
        if action is None:
            raise ConfigError(
                f"--config {path}: 'findernet {' '.join(words)}' has no option {key!r}; known: "
                f"{', '.join(sorted(actions))}"
            )
        command.set_defaults(**{action.dest: _converted(action, value, f"--config {path}: {key}")})
        action.required = False
        if not action.option_strings:
            action.nargs = "?"
        for group in command._mutually_exclusive_groups:
            if action in group._group_actions:
                group.required = False


def _converted(action: argparse.Action, value, where: str):
    """``value`` from the file, checked and converted as the command line would be."""
    if value is None:
        return None
    if isinstance(action, argparse._StoreTrueAction | argparse._StoreFalseAction | argparse.BooleanOptionalAction):
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if isinstance(action, argparse._AppendAction) or action.nargs in ("+", "*") or isinstance(action.nargs, int):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if isinstance(action.nargs, int) and len(value) != action.nargs:
            raise ConfigError(f"{where}: expected a list of {action.nargs} values, got {value!r}")
        return [_one(action, item, where) for item in value]
    return _one(action, value, where)


def _one(action: argparse.Action, value, where: str):
    if isinstance(value, dict | list):
        raise ConfigError(f"{where}: expected one value, got {value!r}")
    text = str(value).lower() if isinstance(value, bool) else str(value)
    try:
        converted = text if action.type is None else action.type(text)
    except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
        raise ConfigError(f"{where}: {exc}") from None
    if action.choices is not None and converted not in action.choices:
        raise ConfigError(f"{where}: {converted!r} is not one of {', '.join(map(str, action.choices))}")
    return converted


def effective_options(args) -> dict:
    """Every option of the parsed command as plain YAML values (paths as text)."""

    def plain(value):
        if isinstance(value, Path):
            return str(value)
        if isinstance(value, list | tuple):
            return [plain(v) for v in value]
        return value

    return {key: plain(value) for key, value in vars(args).items() if key not in INTERNAL}


def write_effective_config(args, options: dict) -> Path | None:
    """config.yaml into the output folder of a command whose --out is a folder, once the run has made it."""
    from findernet.apps.output import write_config
    from findernet.runtime import __version__

    out = getattr(args, "out", None)
    if not isinstance(out, Path) or getattr(args, "out_kind", "folder") != "folder" or not out.is_dir():
        return None
    words = " ".join(args.command_words)
    return write_config(out, {"command": words, "findernet_version": __version__, "options": options})
