"""Every sub-command, given bad arguments, ends with one line on stderr and a non-zero exit, never a traceback."""

import argparse
from pathlib import Path

import pytest

from findernet.cli import OUTPUT_OPTIONS, build_parser, main
from findernet.cli.settings import runnable_commands

COMMANDS = runnable_commands(build_parser())
IDS = [" ".join(words) for words, _ in COMMANDS]


def _required_arguments(parser, missing: Path, out: Path) -> list[str]:
    """Fill every required argument: paths that do not exist as inputs, ``out`` as outputs, 'x' otherwise."""
    argv, positionals = [], []
    for action in parser._actions:
        if not (action.required or not action.option_strings) or isinstance(action, argparse._HelpAction):
            continue
        if action.dest in OUTPUT_OPTIONS:
            value = str(out)
        elif action.type is Path:
            value = str(missing)
        else:
            value = "x"
        if action.option_strings:
            argv += [action.option_strings[0], value]
        else:
            positionals.append(value)
    for group in parser._mutually_exclusive_groups:
        if group.required:
            argv += [group._group_actions[0].option_strings[0], str(missing)]
    return argv + positionals


def _one_error_line(capsys) -> str:
    err = capsys.readouterr().err
    assert "Traceback" not in err
    lines = [line for line in err.splitlines() if line.strip()]
    assert lines and lines[-1].startswith("findernet"), err
    return lines[-1]


def test_every_command_is_found():
    assert {"detect", "slam", "dem", "eval closure", "experiment dyt", "agent", "train"} <= set(IDS)


@pytest.mark.parametrize("words,parser", COMMANDS, ids=IDS)
def test_no_numeric_option_takes_an_unchecked_float(words, parser):
    """A bare ``type=float`` would let nan and inf through: every float option is a checked number."""
    unchecked = [a.option_strings[0] for a in parser._actions if a.type is float]
    assert not unchecked, f"{' '.join(words)}: {unchecked} accept nan"


@pytest.mark.parametrize("words,parser", COMMANDS, ids=IDS)
def test_unknown_option_is_a_usage_error(words, parser, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*words, "--no-such-option"])
    assert exit_.value.code == 2
    assert "error:" in _one_error_line(capsys)


@pytest.mark.parametrize("words,parser", COMMANDS, ids=IDS)
def test_output_that_is_a_file_is_refused_before_work(words, parser, tmp_path, capsys):
    outputs = [
        a
        for a in parser._actions
        if a.dest in OUTPUT_OPTIONS and OUTPUT_OPTIONS[a.dest] == "folder" and parser.get_default("out_kind") is None
    ]
    if not outputs:
        pytest.skip("no folder output")
    blocker = tmp_path / "a-file"
    blocker.write_text("keep me")
    argv = _required_arguments(parser, tmp_path / "missing", tmp_path / "out")
    for action in outputs:
        argv += [action.option_strings[0], str(blocker)]
    assert main([*words, *argv]) == 2
    assert "is not a folder" in _one_error_line(capsys)
    assert blocker.read_text() == "keep me"


@pytest.mark.parametrize("words,parser", COMMANDS, ids=IDS)
def test_missing_input_is_one_line(words, parser, tmp_path, capsys):
    argv = _required_arguments(parser, tmp_path / "missing", tmp_path / "out")
    if str(tmp_path / "missing") not in argv or words == ["keys"]:  # keys: --key is the file it creates
        pytest.skip("no required input path")
    if words == ["agent"]:
        argv += ["--publish"]
    assert main([*words, *argv]) == 2
    assert "missing" in _one_error_line(capsys)


@pytest.mark.parametrize(
    "words,option,value",
    [
        (["dem", "scan.bin"], "--size", "100000"),
        (["dem", "scan.bin"], "--size", "-4"),
        (["dem", "scan.bin"], "--resolution", "nan"),
        (["dem", "scan.bin"], "--resolution", "0"),
        (["dem", "scan.bin"], "--resolution", "inf"),
        (["detect", "--sequence", "S", "--out", "O"], "--exclusion", "-5"),
        (["agent", "--robot", "A", "--detect"], "--bits", "0"),
        (["slam", "--sequence", "S"], "--loop-radius", "nan"),
        (["eval", "detection", "--sequence", "S", "--out", "O"], "--stride", "0"),
    ],
)
def test_numbers_are_checked(words, option, value, capsys):
    with pytest.raises(SystemExit) as exit_:
        main([*words, option, value])
    assert exit_.value.code == 2
    assert option in _one_error_line(capsys)


def test_dem_out_folder_and_suffix(tmp_path, capsys):
    from findernet.io import sample_sequence_path

    scan = sample_sequence_path() / "velodyne" / "000000.bin"
    assert main(["dem", str(scan), "--out", str(tmp_path), "--size", "200", "--resolution", "0.25"]) == 0
    assert f"wrote {tmp_path / '000000.png'}" in capsys.readouterr().out
    assert (tmp_path / "000000.npy").is_file()
    assert main(["dem", str(scan), "--out", str(tmp_path / "dem.jpg")]) == 2
    assert ".png" in _one_error_line(capsys)


def test_unexpected_exception_is_one_line(monkeypatch, capsys):
    import findernet.apps.dem

    def broken(*args, **kwargs):
        raise IndexError("index 7 is out of bounds")

    monkeypatch.setattr(findernet.apps.dem, "dem_from_points", broken)
    from findernet.io import sample_sequence_path

    scan = sample_sequence_path() / "velodyne" / "000000.bin"
    assert main(["dem", str(scan), "--out", "/tmp/unused.png"]) == 3
    line = _one_error_line(capsys)
    assert "IndexError" in line and "FINDERNET_TRACEBACK" in line
