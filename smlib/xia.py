"""The Xia style dataset: file names and labels, the held-out and validation splits, where the data is.

Files are named ``style_fileIndex_take.bvh`` (``angry_13_000.bvh`` is an angry run, take 0). The
style is one of the 8 ``STYLES``; the *file index* 1-28 names a motion (``walk_lturn_s1``,
``run_run``, ...) whose first word is its *content class*, one of the 6 ``CONTENTS``. Labels are
positions in those tuples (reference pipeline section 1; ``docs/reference.md``).

Three splits of the clips, always of whole clips, so no two splits share a frame:

- **held-out** (``holdout_split``): never seen by any model, classifier or normaliser, and never
  used to make a decision; the final numbers are measured on it;
- **validation** (``validation_split``, carved out of the training clips): where recipe decisions
  are made; used only when asked for (``load_dataset(validation=True)``);
- **train**: everything else.
"""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path
from typing import NamedTuple, Sequence, TypeVar

import numpy as np

from smlib import config
from smlib.download import REST_FILE, is_clip_file
from smlib.errors import DataError

__all__ = [
    "STYLES", "CONTENTS", "MOTION_NAMES", "CONTENT_OF_INDEX", "CONTENT_FULL_NAMES", "Labels", "TEST_QUOTA",
    "HOW_TO_GET_DATA", "ClipName", "style_label", "content_label", "parse_labels", "grid_labels", "parse_clip_name",
    "LABELS_FILE", "read_labels", "canonical_names", "list_clips", "PathLike", "SPLIT_RULES", "reference_split",
    "choose_split_rule", "holdout_split", "validation_split", "ensure_xia",
]

#: Style labels in the reference order (label = position).
STYLES = ("angry", "childlike", "depressed", "neutral", "old", "proud", "sexy", "strutting")
#: Content class labels (label = position). A file's index 1..28 maps to one of these.
CONTENTS = ("walk", "run", "jump", "kick", "punch", "trans")

#: File index (1..28) -> full motion name; the class is the part before the first "_".
MOTION_NAMES = {
    1: "walk_s1", 2: "walk_s2", 3: "walk_lturn_s1", 4: "walk_rturn_s1", 5: "walk_lturn_l1",
    6: "walk_lturn_l2", 7: "walk_l1", 8: "walk_l2", 9: "walk_rturn_s2", 10: "walk_lturn_s2",
    11: "walk_rturn_l1", 12: "walk_lturn_l3",
    13: "run_run", 14: "run_lturn", 15: "run_rturn",
    16: "jump_1", 17: "jump_2",
    18: "punch_r", 19: "punch_l", 20: "punch_qr", 21: "punch_ql",
    22: "kick_l", 23: "kick_r",
    24: "trans_jump2walk", 25: "trans_walk2jump", 26: "trans_punch2kick", 27: "trans_walk2punch",
    28: "trans_run2jump",
}
#: File index (1..28) -> content class name, e.g. ``CONTENT_OF_INDEX[13] == "run"``.
CONTENT_OF_INDEX = {index: name.split("_")[0] for index, name in MOTION_NAMES.items()}
CONTENT_FULL_NAMES = MOTION_NAMES  # an alias

#: Labels as callers give them: a name, an id, ``"all"``, ``"a,b"`` or a list of those.
Labels = str | int | Sequence[str | int]

#: The reference puts the first clips of each (style, content class) into its test split.
TEST_QUOTA = {"walk": 3, "run": 1, "jump": 1, "kick": 1, "punch": 1, "trans": 0}

HOW_TO_GET_DATA = (
    "Get the 56-file public subset with `smlib download --dest DIR` and set "
    "SMLIB_DATA=DIR; for the full release add `--zip mocap_xia.zip`, or pass the zip itself to "
    "`smlib prepare --data`."
)


class ClipName(NamedTuple):
    """The parts of ``style_fileIndex_take.bvh``: ``angry_13_000.bvh`` is an angry run, take 0."""

    style: str
    file_index: int  # 1..28, the motion (see MOTION_NAMES); not a class label
    content: str  # the class: walk, run, jump, kick, punch or trans
    take: int

    @property
    def style_label(self) -> int:
        return STYLES.index(self.style)

    @property
    def content_label(self) -> int:
        return CONTENTS.index(self.content)


def style_label(name: str) -> int:
    """Label of a style name: ``style_label("old") == 4``."""
    if name not in STYLES:
        raise DataError(f"unknown style {name!r}; expected one of {', '.join(STYLES)}")
    return STYLES.index(name)


def content_label(name: str) -> int:
    """Label of a content class name: ``content_label("kick") == 3`` (not a file index)."""
    if name not in CONTENTS:
        raise DataError(f"unknown content {name!r}; expected one of {', '.join(CONTENTS)}")
    return CONTENTS.index(name)


def parse_labels(values: Labels, names: Sequence[str], kind: str) -> list[int]:
    """Label ids from ``"all"``, a name, ``"a,b"``, an int or a list of those; lists the valid names if unknown."""
    if isinstance(values, (str, int, np.integer)):
        values = [values]
    ids: list[int] = []
    for value in values:
        if isinstance(value, str):
            for part in (p.strip() for p in value.split(",") if p.strip()):
                if part == "all":
                    ids.extend(range(len(names)))
                elif part in names:
                    ids.append(names.index(part))
                elif part.isdigit() and int(part) < len(names):
                    ids.append(int(part))
                else:
                    raise DataError(f"unknown {kind} {part!r}; valid {kind}s: {', '.join(names)} (or 'all')")
        elif 0 <= int(value) < len(names):
            ids.append(int(value))
        else:
            raise DataError(f"{kind} label {value} out of range; valid: 0..{len(names) - 1} ({', '.join(names)})")
    if not ids:
        raise DataError(f"no {kind} given; valid {kind}s: {', '.join(names)} (or 'all')")
    return ids


def grid_labels(styles: Labels, contents: Labels, n: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Style and content ids ``[N]`` of ``generate``'s output: style-major, then content, then ``n`` repeats."""
    style_ids = parse_labels(styles, STYLES, "style")
    content_ids = parse_labels(contents, CONTENTS, "content")
    if n < 1:
        raise DataError(f"n must be a positive number of clips per label pair, got {n}")
    pairs = [(s, c) for s in style_ids for c in content_ids for _ in range(n)]
    return np.array([p[0] for p in pairs], np.int64), np.array([p[1] for p in pairs], np.int64)


def parse_clip_name(path: str | os.PathLike) -> ClipName:
    """Split ``.../style_fileIndex_take.bvh`` into its labelled parts; DataError if mis-named."""
    name = Path(path).name
    expected = "expected style_contentIndex_take.bvh (the middle number is the motion's file index 1..28), e.g. angry_13_000.bvh"
    parts = name[: -len(".bvh")].split("_") if name.endswith(".bvh") else []
    if len(parts) != 3 or not parts[1].isdigit() or not parts[2].isdigit():
        raise DataError(f"{path}: file name {name!r} does not follow the Xia pattern; {expected}")
    style, index, take = parts[0], int(parts[1]), int(parts[2])
    if style not in STYLES:
        raise DataError(f"{path}: unknown style {style!r}; expected one of {', '.join(STYLES)}")
    if index not in CONTENT_OF_INDEX:
        listing = ", ".join(f"{i} {n}" for i, n in MOTION_NAMES.items())
        raise DataError(f"{path}: unknown file index {index}; expected 1..28: {listing}")
    return ClipName(style, index, CONTENT_OF_INDEX[index], take)


#: A folder of your own clips names their labels in this file: ``file,style,content`` per line.
LABELS_FILE = "labels.csv"


def read_labels(folder: str | os.PathLike) -> dict[str, tuple[str, str]]:
    """``{file name: (style, content)}`` from a folder's ``labels.csv`` (header ``file,style,content``).

    Styles and contents must be among ``STYLES`` and ``CONTENTS`` (the model's labels); every
    listed file must exist; DataError names the line at fault.
    """
    path = Path(folder) / LABELS_FILE
    lines = path.read_text().splitlines()
    if not lines or [c.strip() for c in lines[0].split(",")] != ["file", "style", "content"]:
        raise DataError(f"{path}:1: expected the header 'file,style,content'")
    labels: dict[str, tuple[str, str]] = {}
    for number, line in enumerate(lines[1:], 2):
        if not line.strip():
            continue
        cells = [c.strip() for c in line.split(",")]
        if len(cells) != 3:
            raise DataError(f"{path}:{number}: expected 3 comma-separated values (file,style,content), got {line!r}")
        name, style, content = cells
        if style not in STYLES:
            raise DataError(f"{path}:{number}: unknown style {style!r}; expected one of {', '.join(STYLES)}")
        if content not in CONTENTS:
            raise DataError(f"{path}:{number}: unknown content {content!r}; expected one of {', '.join(CONTENTS)}")
        if name in labels:
            raise DataError(f"{path}:{number}: {name} is listed twice")
        if not (Path(folder) / name).is_file():
            raise DataError(f"{path}:{number}: {name}: no such file in {folder}")
        labels[name] = (style, content)
    if not labels:
        raise DataError(f"{path}: no clips listed")
    return labels


def canonical_names(labels: dict[str, tuple[str, str]]) -> dict[str, str]:
    """``{file name: style_fileIndex_take.bvh}`` for labelled clips, so that the splits treat them like
    Xia files: the file index is the first of the content class (walk 1, run 13, ...), the take
    counts the clips of one (style, content) in file-name order."""
    first_index = {content: min(i for i, c in CONTENT_OF_INDEX.items() if c == content) for content in CONTENTS}
    takes: Counter[tuple[str, str]] = Counter()
    names = {}
    for name in sorted(labels):
        style, content = labels[name]
        names[name] = f"{style}_{first_index[content]:02d}_{takes[(style, content)]:03d}.bvh"
        takes[(style, content)] += 1
    return names


def list_clips(folder: str | os.PathLike) -> list[Path]:
    """The clip files of a BVH folder in sorted order (``rest.bvh`` and hidden files skipped).

    Files are named ``style_contentIndex_take.bvh``, or any name when the folder has a
    ``labels.csv`` (``read_labels``) that lists every clip.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: no such folder. {HOW_TO_GET_DATA}")
    paths = sorted(p for p in folder.glob("*.bvh") if is_clip_file(p.name))
    if not paths:
        raise DataError(f"{folder}: no .bvh files in this folder. {HOW_TO_GET_DATA}")
    if (folder / LABELS_FILE).is_file():
        labels = read_labels(folder)
        unlisted = [p.name for p in paths if p.name not in labels]
        if unlisted:
            raise DataError(f"{folder / LABELS_FILE}: does not list {', '.join(unlisted[:5])}; "
                            "expected a line file,style,content for every clip")
        return paths
    for path in paths:
        parse_clip_name(path)
    return paths


# ----------------------------------------------------------------------------------------------
# Splits

PathLike = TypeVar("PathLike", str, os.PathLike)
SPLIT_RULES = ("auto", "reference", "rotation")


def _sorted_clips(names: Sequence[PathLike]) -> list[tuple[PathLike, ClipName]]:
    kept = [name for name in names if Path(name).name != REST_FILE]
    return [(name, parse_clip_name(name)) for name in sorted(kept, key=lambda n: Path(n).name)]


def reference_split(names: Sequence[PathLike]) -> tuple[list[PathLike], list[PathLike]]:
    """The reference's ``(test, train)`` split of clip names, each in sorted order.

    Per style, the first 3 walk clips and the first run, jump, kick and punch clip (sorted by
    name) are test clips; everything else, trans included, is training data. ``rest.bvh`` is
    skipped. On the full 572-file release this gives 56 test and 516 training clips.
    """
    taken: Counter[tuple[str, str]] = Counter()
    test, train = [], []
    for name, clip in _sorted_clips(names):
        key = (clip.style, clip.content)
        if taken[key] < TEST_QUOTA[clip.content]:
            taken[key] += 1
            test.append(name)
        else:
            train.append(name)
    return test, train


def _groups(clips: list[tuple[PathLike, ClipName]]) -> dict[tuple[str, str], list[int]]:
    """(style, content) -> positions of its clips in ``clips`` (sorted by name)."""
    groups: dict[tuple[str, str], list[int]] = {}
    for i, (_, clip) in enumerate(clips):
        groups.setdefault((clip.style, clip.content), []).append(i)
    return groups


def _rotation_split(clips: list[tuple[PathLike, ClipName]], shift: int = 0,
                    several: Sequence[int] | None = None, single: Sequence[int] | None = None) -> set[int]:
    """Positions chosen by the rotation rule (see ``holdout_split`` and ``validation_split``).

    A (style, content) group with several takes gives its last take; a content with one clip
    per style gives the clip of style ``i`` when ``(i + shift) % m`` is the content's place among
    the m one-take contents. ``several`` / ``single`` restrict each kind to some style positions.
    """
    groups = _groups(clips)
    styles = sorted({clip.style for _, clip in clips}, key=STYLES.index)
    one_take = sorted({c for (_, c), members in groups.items() if len(members) == 1}, key=CONTENTS.index)
    chosen = set()
    for (style, content), members in groups.items():
        position = styles.index(style)
        if len(members) > 1:
            if several is None or position in several:
                chosen.add(members[-1])
        elif (single is None or position in single) and (position + shift) % len(one_take) == one_take.index(content):
            chosen.add(members[0])
    return chosen


def choose_split_rule(names: Sequence[PathLike], rule: str = "auto") -> str:
    """Resolve ``"auto"``: ``"reference"`` when the reference split trains on every content class
    it holds out (the full release), else ``"rotation"`` (the 56-file subset)."""
    if rule not in SPLIT_RULES:
        raise DataError(f"unknown split rule {rule!r}; expected one of {', '.join(SPLIT_RULES)}")
    if rule != "auto":
        return rule
    test, train = reference_split(names)
    trained = {parse_clip_name(n).content for n in train}
    return "reference" if {parse_clip_name(n).content for n in test} <= trained else "rotation"


def _partition(clips: list[tuple[PathLike, ClipName]], chosen: set[int]) -> tuple[list[PathLike], list[PathLike]]:
    return ([name for i, (name, _) in enumerate(clips) if i in chosen],
            [name for i, (name, _) in enumerate(clips) if i not in chosen])


def holdout_split(
    names: Sequence[PathLike], rule: str = "auto"
) -> tuple[list[PathLike], list[PathLike]]:
    """Split clip names into ``(heldout, train)``, each sorted, for honest evaluation.

    Held-out clips are whole clips, so no held-out window shares a frame with a training window.

    - ``"reference"``: held-out = the reference test split (``reference_split``). Right for the
      full release, where the other 516 clips train.
    - ``"rotation"``: for the 56-file public subset, which *is* the reference test split (the
      reference rule would leave nothing to train on). Every (style, content) group with several
      takes holds out its last take (walk take 002 of every style); contents with one clip per
      style hold out the clip of every m-th style, rotating (m = the number of such contents), so
      every content class has held-out clips and every style keeps most contents for training.
      On the subset: walk 002 of all 8 styles, run {angry, old}, jump {childlike, proud},
      kick {depressed, sexy}, punch {neutral, strutting}: 16 held-out and 40 training clips.
      Those 8 non-walk (style, content) pairs are never seen in training.
    - ``"auto"``: see ``choose_split_rule``.
    """
    rule = choose_split_rule(names, rule)
    if rule == "reference":
        return reference_split(names)
    clips = _sorted_clips(names)
    return _partition(clips, _rotation_split(clips))


def validation_split(
    train_names: Sequence[PathLike], rule: str = "rotation"
) -> tuple[list[PathLike], list[PathLike]]:
    """Carve ``(validation, train)`` out of the TRAINING clip names (after ``holdout_split``).

    Recipe decisions are made on the validation clips; the held-out clips stay untouched until
    the final measurement (``docs/decisions.md``).

    - ``"rotation"`` (the 56-file subset's 40 training clips): walk take 001 of the styles old,
      proud, sexy and strutting, and one clip of each one-take content, from the other four
      styles, the rotation shifted by one against the held-out one: jump {angry},
      kick {childlike}, punch {depressed}, run {neutral}. 8 validation and 32 training clips;
      every content class is in both.
    - ``"reference"`` (the full release's 516 training clips): the last take of every
      (style, content) group that has at least 4 training clips.
    """
    clips = _sorted_clips(train_names)
    if rule == "rotation":
        half = len({clip.style for _, clip in clips}) // 2
        return _partition(clips, _rotation_split(clips, shift=1, several=range(half, 2 * half),
                                                 single=range(half)))
    if rule == "reference":
        return _partition(clips, {members[-1] for members in _groups(clips).values() if len(members) >= 4})
    raise DataError(f"unknown validation rule {rule!r}; expected 'rotation' or 'reference'")


def ensure_xia(dest: str | os.PathLike | None = None, progress: bool = True) -> Path:
    """The Xia data: ``dest`` if given, else ``SMLIB_DATA``, else the cached 56-file subset.

    The subset is downloaded (``smlib.download``) into ``dest`` or ``~/.cache/smlib/xia/bvh`` when
    absent; ``SMLIB_DATA`` is used as it is and must exist.
    """
    if dest is None and config.data_dir() is not None:
        path = config.data_dir()
        if not path.exists():
            raise DataError(f"SMLIB_DATA={path}: no such file or folder. {HOW_TO_GET_DATA}")
        if path.is_dir():
            list_clips(path)
        return path
    from smlib import download

    folder = Path(dest).expanduser() if dest is not None else config.DEFAULT_CACHE / "xia" / "bvh"
    if all((folder / name).is_file() for name in download.checksums()):
        return folder
    try:
        return download.download_subset(folder, progress=progress)
    except DataError as error:
        raise DataError(f"{error} {HOW_TO_GET_DATA}") from None
