"""The command line: the command list, --version, and one way to fail (one line, exit 1); only
``smlib.cli`` knows argparse, and fast mode is applied there, not in the presets."""

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

from smlib import __version__
from smlib.cli import COMMANDS, command_parser, main

PACKAGE = Path(__file__).resolve().parent.parent / "smlib"


def run_cli(*args: str, **env: str) -> subprocess.CompletedProcess:
    import os

    return subprocess.run([sys.executable, "-m", "smlib", *args], capture_output=True, text=True,
                          env={**os.environ, **env}, timeout=120)


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS) and "usage: smlib" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as exit:
        main(["--version"])
    assert exit.value.code == 0 and capsys.readouterr().out.strip() == f"smlib {__version__}"


def test_unknown_command_names_the_valid_ones():
    result = run_cli("trian")
    assert result.returncode == 2
    assert "unknown command 'trian'" in result.stderr and "train" in result.stderr


def test_every_command_module_follows_the_cli_contract():
    import importlib

    for name, (module_name, _) in COMMANDS.items():
        assert module_name == f"smlib.cli.{name}"
        module = importlib.import_module(module_name)
        assert callable(module.add_arguments) and callable(module.run), module_name


def _imports(path: Path) -> set[str]:
    """The top-level module names ``path`` imports anywhere in its code."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_only_the_cli_package_imports_argparse():
    modules = sorted(PACKAGE.rglob("*.py"))
    assert PACKAGE / "cli" / "train.py" in modules and "argparse" in _imports(PACKAGE / "cli" / "train.py")
    outside = [p.relative_to(PACKAGE).as_posix() for p in modules if "cli" not in p.relative_to(PACKAGE).parts]
    assert len(outside) > 20 and [m for m in outside if "argparse" in _imports(PACKAGE / m)] == []


@pytest.mark.parametrize("fast, steps, every", [("0", 7_500, 500), ("1", 20, 10)])
def test_train_applies_fast_mode_to_the_preset(monkeypatch, capsys, fast, steps, every):
    monkeypatch.setenv("SMLIB_FAST", fast)
    assert main(["train", "--preset", "cpu", "--print-config"]) == 0
    cfg = json.loads(capsys.readouterr().out)
    assert (cfg["max_steps"], cfg["checkpoint_every"]) == (steps, every)
    assert main(["train", "--preset", "cpu", "--max-steps", "7", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["max_steps"] == 7


@pytest.mark.parametrize("name", list(COMMANDS))
def test_every_option_has_help_and_shows_its_default(name):
    parser = command_parser(name)
    for action in parser._actions:
        if action.dest == "help":
            continue
        assert action.help, f"smlib {name} {action.option_strings}: no help text"
    text = parser.format_help()
    assert "(default:" in text


@pytest.mark.parametrize("args, message", [
    (["sample", "--checkpoint", "no/such/run", "--out", "OUT"], "no/such/run"),
    (["sample", "--style", "grumpy", "--out", "OUT"], "unknown style 'grumpy'"),
    (["sample", "--transfer-from", "missing.bvh", "--out", "OUT"], "missing.bvh: no such file"),
    (["sample", "--sampler", "ddpm", "--sampling-steps", "10", "--out", "OUT"], "--sampling-steps applies to DDIM"),
    (["evaluate", "--checkpoint", "no/such/run"], "no/such/run"),
    (["evaluate", "--final-timestep", "999", "--out", "OUT"], "--final-timestep 999: expected 0 to 998"),
    (["evaluate", "--sampler", "ddpm", "--final-timestep", "0", "--out", "OUT"], "apply to DDIM"),
    (["prepare", "--data", "no/such/folder"], "no/such/folder: no such file or folder"),
    (["train", "--out", "OUT", "--set", "model.wdth=3"], "unknown key 'wdth'"),
])
def test_bad_input_is_one_line_and_exit_1(tmp_path, args, message):
    args = [a.replace("OUT", str(tmp_path / "out")) for a in args]
    result = run_cli(*args, SMLIB_FAST="1")
    assert result.returncode == 1, result.stderr
    assert "Traceback" not in result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], result.stderr


def test_a_truncated_bvh_and_an_unreachable_download_are_one_line_too(tmp_path, bvh_dir):
    text = (bvh_dir / "angry_13_000.bvh").read_text()
    folder = tmp_path / "bvh"
    folder.mkdir()
    (folder / "angry_13_000.bvh").write_text(text[: len(text) // 2])
    result = run_cli("prepare", "--data", str(folder), "--quiet")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: ") and "angry_13_000.bvh" in result.stderr
    result = run_cli("prepare", "--quiet", SMLIB_DATA="", SMLIB_CACHE=str(tmp_path / "cache"),
                     SMLIB_XIA_URL="http://127.0.0.1:1/")
    assert result.returncode == 1 and "Traceback" not in result.stderr
    assert result.stderr.startswith("error: ") and "could not be fetched" in result.stderr
