"""smlib.xia: names, labels, the held-out and validation splits, where the data is."""

from __future__ import annotations

import random
import re
from collections import Counter
from pathlib import Path

import pytest

from smlib import xia as X
from smlib.errors import DataError
from synthetic import SUBSET


def test_labels_follow_the_reference_order():
    assert X.STYLES == ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy",
                        "strutting")
    assert X.CONTENTS == ("walk", "run", "jump", "kick", "punch", "trans")
    assert sorted(X.CONTENT_OF_INDEX) == list(range(1, 29))
    sizes = Counter(X.CONTENT_OF_INDEX.values())
    assert sizes == {"walk": 12, "run": 3, "jump": 2, "punch": 4, "kick": 2, "trans": 5}
    assert [X.CONTENT_OF_INDEX[i] for i in (1, 12, 13, 16, 18, 21, 22, 23, 24)] == [
        "walk", "walk", "run", "jump", "punch", "punch", "kick", "kick", "trans"]
    assert X.style_label("strutting") == 7 and X.content_label("kick") == 3


def test_parse_clip_name():
    clip = X.parse_clip_name(Path("some/folder/proud_22_001.bvh"))
    assert clip == X.ClipName("proud", 22, "kick", 1)
    assert (clip.style_label, clip.content_label) == (5, 3)


@pytest.mark.parametrize(
    "name, complaint",
    [
        ("angry_13.bvh", "style_contentIndex_take"),
        ("angry_13_000_x.bvh", "style_contentIndex_take"),
        ("angry_13_000.txt", "style_contentIndex_take"),
        ("angry_ab_000.bvh", "style_contentIndex_take"),
        ("rest.bvh", "style_contentIndex_take"),
        ("happy_13_000.bvh", "angry, childlike, depressed, neutral, old, proud, sexy, strutting"),
        ("angry_29_000.bvh", "1 walk_s1"),
        ("angry_0_000.bvh", "28 trans_run2jump"),
    ],
)
def test_bad_clip_names_name_the_file_and_the_valid_values(name, complaint):
    with pytest.raises(DataError) as error:
        X.parse_clip_name(f"dir/{name}")
    assert name in str(error.value) and complaint in str(error.value)


def test_label_helpers_list_the_valid_names():
    with pytest.raises(DataError, match="expected one of angry, childlike"):
        X.style_label("happy")
    with pytest.raises(DataError, match="expected one of walk, run, jump, kick, punch, trans"):
        X.content_label("swim")



# --------------------------------------------------------------------------------- splits


def read_info(path: Path) -> dict:
    """The three-level YAML of xia_full.info (subset -> distribution -> style -> content: n)."""
    info: dict = {}
    subset = style = None
    for line in path.read_text().splitlines():
        depth = (len(line) - len(line.lstrip())) // 2
        key, _, value = line.strip().partition(":")
        if line.startswith("- "):
            info["test_files"].append(line[2:].strip())
        elif key == "test_files":
            info["test_files"] = []
        elif depth == 0:
            subset = key
            info[subset] = {"distribution": {}}
        elif depth == 1 and key == "num_clips":
            info[subset]["num_clips"] = int(value)
        elif depth == 2:
            style = key
            info[subset]["distribution"][style] = {}
        elif depth == 3:
            info[subset]["distribution"][style][key] = int(value)
    return info


def full_release_listing(info: dict) -> list[str]:
    """572 plausible names: the info's test files plus trainfull clips sorting after them."""
    first_index = {"walk": 1, "run": 13, "jump": 16, "punch": 18, "kick": 22, "trans": 24}
    indices = {c: [i for i, k in X.CONTENT_OF_INDEX.items() if k == c] for c in first_index}
    names = list(info["test_files"])
    for style, row in info["trainfull"]["distribution"].items():
        for content, count in row.items():
            taken = {n for n in names if n.startswith(f"{style}_")}
            for k in range(count):  # spread over the class's indices, takes from 010 on
                index = indices[content][k % len(indices[content])]
                name = f"{style}_{index:02d}_{10 + k:03d}.bvh"
                assert name not in taken
                names.append(name)
    return names + ["rest.bvh"]


def distribution(names: list[str]) -> dict:
    counts = Counter((X.parse_clip_name(n).style, X.parse_clip_name(n).content) for n in names)
    return {s: {c: counts[(s, c)] for c in X.CONTENTS} for s in X.STYLES}


def test_reference_split_reproduces_the_full_release_info(reference_dir):
    info = read_info(reference_dir / "xia_full.info")
    names = full_release_listing(info)
    random.Random(0).shuffle(names)
    test, train = X.reference_split(names)
    assert len(test) == info["test"]["num_clips"] == 56
    assert len(train) == info["trainfull"]["num_clips"] == 516
    assert test == info["test_files"]
    assert distribution(test) == info["test"]["distribution"]
    assert distribution(train) == info["trainfull"]["distribution"]
    # train windows (1452 in the info) depend on the unknown clip lengths: not checkable here
    assert X.holdout_split(names) == (test, train)
    assert X.choose_split_rule(names) == "reference"


def test_rotation_split_of_the_public_subset():
    assert X.reference_split(SUBSET) == (SUBSET, [])
    assert X.choose_split_rule(SUBSET) == "rotation"
    heldout, train = X.holdout_split(list(reversed(SUBSET)))
    assert sorted(heldout + train) == SUBSET and not set(heldout) & set(train)
    assert (len(heldout), len(train)) == (16, 40)
    clips = [X.parse_clip_name(n) for n in heldout]
    walks = [c for c in clips if c.content == "walk"]
    assert sorted(c.style for c in walks) == sorted(X.STYLES) and {c.take for c in walks} == {2}
    others = {(c.content, c.style) for c in clips if c.content != "walk"}
    assert others == {("run", "angry"), ("run", "old"), ("jump", "childlike"), ("jump", "proud"),
                      ("kick", "depressed"), ("kick", "sexy"), ("punch", "neutral"),
                      ("punch", "strutting")}
    present = {c.content for c in map(X.parse_clip_name, SUBSET)}
    trained = {c.content for c in map(X.parse_clip_name, train)}
    assert {c.content for c in clips} == present == trained


def test_holdout_split_rejects_unknown_rules():
    with pytest.raises(DataError, match="auto, reference, rotation"):
        X.holdout_split(SUBSET, "random")


def test_ensure_xia_with_a_missing_smlib_data(monkeypatch, tmp_path):
    monkeypatch.setenv("SMLIB_DATA", str(tmp_path / "nowhere"))
    with pytest.raises(DataError, match=re.escape(f"SMLIB_DATA={tmp_path / 'nowhere'}")):
        X.ensure_xia()
    monkeypatch.setenv("SMLIB_DATA", str(tmp_path))
    with pytest.raises(DataError, match="no .bvh files"):
        X.ensure_xia()



def test_validation_split_carves_decision_clips_out_of_the_training_clips():
    heldout, train = X.holdout_split(SUBSET)
    validation, rest = X.validation_split(train)
    assert sorted(validation + rest) == sorted(train) and not set(validation) & set(heldout)
    assert (len(validation), len(rest)) == (8, 32)
    clips = [X.parse_clip_name(n) for n in validation]
    walks = [c for c in clips if c.content == "walk"]
    assert sorted(c.style for c in walks) == ["old", "proud", "sexy", "strutting"] and {c.take for c in walks} == {1}
    others = {(c.content, c.style) for c in clips if c.content != "walk"}
    assert others == {("jump", "angry"), ("kick", "childlike"), ("punch", "depressed"), ("run", "neutral")}
    trained = {X.parse_clip_name(n).content for n in rest}
    assert {c.content for c in clips} == trained == {"walk", "run", "jump", "kick", "punch"}
    with pytest.raises(DataError, match="unknown validation rule"):
        X.validation_split(train, "random")

