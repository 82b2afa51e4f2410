import subprocess
import sys

from smlib.cli import COMMANDS, main


def test_help_lists_every_command(capsys):
    assert main([]) == 2
    out = capsys.readouterr().out
    assert all(name in out for name in COMMANDS)


def test_unknown_command_names_the_valid_ones():
    result = subprocess.run([sys.executable, "-m", "smlib", "trian"], capture_output=True, text=True)
    assert result.returncode == 2
    assert "unknown command 'trian'" in result.stderr and "train" in result.stderr


def test_every_command_module_follows_the_cli_contract():
    import importlib

    for module_name, _ in COMMANDS.values():
        module = importlib.import_module(module_name)
        assert callable(module.add_cli_arguments) and callable(module.cli_main), module_name
