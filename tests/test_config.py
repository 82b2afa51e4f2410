"""Fast mode, the data folder and config dataclasses from dicts (smlib.config)."""

import dataclasses

import pytest

from smlib import config
from smlib.errors import SmlibError


@pytest.mark.parametrize("value, fast", [("1", True), ("true", True), (" YES ", True), ("0", False), ("", False)])
def test_budget_follows_smlib_fast_at_each_call(monkeypatch, value, fast):
    monkeypatch.setenv("SMLIB_FAST", value)
    assert config.fast_mode() is fast and config.budget(2000, 20) == (20 if fast else 2000)


def test_data_dir_reads_smlib_data(monkeypatch, tmp_path):
    monkeypatch.delenv("SMLIB_DATA", raising=False)
    assert config.data_dir() is None
    monkeypatch.setenv("SMLIB_DATA", str(tmp_path))
    assert config.data_dir() == tmp_path


def test_package_dir_holds_this_package():
    assert (config.package_dir() / "config.py").is_file()


def test_dataclass_from_dict_names_unknown_keys():
    @dataclasses.dataclass
    class Small:
        width: int = 32
        depth: int = 2

    assert config.dataclass_from_dict(Small, {"width": 8}) == Small(8, 2)
    with pytest.raises(SmlibError, match=r"unknown Small keys \['wdith'\]; valid keys: \['depth', 'width'\]"):
        config.dataclass_from_dict(Small, {"wdith": 8})
