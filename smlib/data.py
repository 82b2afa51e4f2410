"""Prepared data: the Xia clips as features, split, windowed and normalised, cached.

Pipeline (reference pipeline sections 1-4; each step lives in its own module):

1. every BVH ``style_fileIndex_take.bvh`` becomes a whole clip of raw features ``[T, 132]`` at
   30 fps (``smlib.clips.read_clip``, the reader editing and own-data training use too);
2. the clips are split into held-out, (optionally) validation and training clips (``smlib.xia``);
3. each clip is cut into overlapping 32-frame windows (``smlib.windows``);
4. a ``Normalizer`` fit on the training windows only maps the 128 motion channels to z-scores
   (``smlib.normalize``);
5. ``XiaDataset`` serves ``{x [128, T], contacts [4, T], style, content}`` for training.

``prepare`` runs steps 1-4 once and stores the result in a ``.npz`` (``PreparedData``);
``load_dataset`` caches it by a hash of the input files.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
import zipfile
from collections import Counter
from dataclasses import dataclass
from functools import partial
from pathlib import Path, PurePosixPath
from typing import Any, Sequence

import numpy as np
import torch
from tqdm.auto import tqdm

from smlib import config
from smlib.download import is_clip_file
from smlib.errors import BVHError, DataError
from smlib.files import atomic_write
from smlib.layout import N_FEATURES, N_MOTION
from smlib.normalize import DEFAULT_STD_FLOOR, Normalizer
from smlib.windows import QUATERNION_SIGNS, WINDOW_FIELDS, WindowSet, window_clips
from smlib.xia import (
    CONTENTS, HOW_TO_GET_DATA, LABELS_FILE, SPLIT_RULES, canonical_names, choose_split_rule, ensure_xia,
    holdout_split, list_clips, parse_clip_name, read_labels, validation_split,
)

__all__ = ["PREPARED_FORMAT", "SPLITS", "XiaDataset", "PreparedData", "data_hash", "prepare", "load_dataset"]

#: Version of the prepared ``.npz`` layout; 3: windows know whether they are padded, and the
#: optional validation split.
PREPARED_FORMAT = 3
SPLITS = ("train", "validation", "heldout")


class XiaDataset(torch.utils.data.Dataset):
    """Training items ``{x [128, T] z-scores, contacts [4, T] 0/1, style, content}``.

    Everything is normalised once up front, so ``__getitem__`` only indexes tensors.
    """

    def __init__(self, windows: WindowSet, normalizer: Normalizer):
        raw = torch.from_numpy(windows.windows.transpose(0, 2, 1).copy())  # [K, 132, T]
        self.x = normalizer.normalize(raw[:, :N_MOTION]).float()
        self.contacts = raw[:, N_MOTION:].float()
        self.styles = torch.from_numpy(windows.styles.astype(np.int64))
        self.contents = torch.from_numpy(windows.contents.astype(np.int64))
        self.normalizer = normalizer

    def __len__(self) -> int:
        return len(self.x)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        return {"x": self.x[i], "contacts": self.contacts[i], "style": self.styles[i],
                "content": self.contents[i]}


@dataclass
class PreparedData:
    """Everything training and evaluation need, as stored in the prepared ``.npz``.

    ``clip_split[i]`` says where clip ``i`` went: ``"train"``, ``"validation"`` or ``"heldout"``.
    The normaliser is fit on the training windows only; the validation set is empty unless the
    data was prepared with ``validation=True``.
    """

    clip_names: list[str]  # file stems, sorted
    clips: list[np.ndarray]  # whole clips [T_i, 132], unpadded raw features
    clip_styles: np.ndarray  # [n] int64
    clip_contents: np.ndarray  # [n] int64
    clip_split: np.ndarray  # [n] str: "train" | "validation" | "heldout"
    train: WindowSet
    validation: WindowSet
    heldout: WindowSet
    normalizer: Normalizer
    split_rule: str
    data_hash: str  # sha256 over the sorted input file names and bytes
    source: str = ""  # name of the folder / zip it came from
    quaternion_signs: str = "continuous"  # how the windows' quaternion signs were chosen
    format_version: int = PREPARED_FORMAT

    @property
    def clip_heldout(self) -> np.ndarray:
        """``[n]`` bool: the held-out clips."""
        return self.clip_split == "heldout"

    @property
    def has_validation(self) -> bool:
        return len(self.validation) > 0

    @property
    def split_name(self) -> str:
        """How the clips were split: the held-out rule, plus ``+validation`` when validation
        clips were carved out of the training clips (runs record it; ``runs.check_data``)."""
        return self.split_rule + ("+validation" if self.has_validation else "")

    @classmethod
    def from_clips(
        cls,
        names: Sequence[str],
        clips: Sequence[np.ndarray],
        *,
        split: str = "auto",
        validation: bool = False,
        std_floor: float = DEFAULT_STD_FLOOR,
        data_hash: str = "",
        source: str = "",
        quaternion_signs: str = "continuous",
    ) -> PreparedData:
        """Split, window and normalise whole clips ``[T_i, 132]`` named ``style_index_take``.

        ``clips`` keep the reference features exactly; the windows get continuous quaternion
        signs unless ``quaternion_signs="as_is"`` (see ``continuous_quaternion_signs``).
        ``validation=True`` carves validation clips out of the training clips
        (``xia.validation_split``).
        """
        if len(names) != len(clips):
            raise DataError(f"{len(names)} names for {len(clips)} clips")
        stems = [Path(n).stem for n in names]
        order = sorted(range(len(stems)), key=lambda i: stems[i])
        stems, clips = [stems[i] for i in order], [np.asarray(clips[i], np.float64) for i in order]
        for stem, clip in zip(stems, clips):
            if clip.ndim != 2 or clip.shape[1] != N_FEATURES or len(clip) == 0:
                raise DataError(f"{stem}: expected features [T, {N_FEATURES}], got {clip.shape}")
        if len(set(stems)) != len(stems):
            twice = sorted(s for s, n in Counter(stems).items() if n > 1)
            raise DataError(f"clip names must be unique; repeated: {', '.join(twice)}")
        files = [f"{s}.bvh" for s in stems]
        parsed = [parse_clip_name(f) for f in files]
        rule = choose_split_rule(files, split)
        heldout_names, train_names = holdout_split(files, rule)
        validation_names = validation_split(train_names, rule)[0] if validation else []
        if not train_names or not heldout_names or len(validation_names) == len(train_names):
            raise DataError(
                f"too few clips: {len(stems)} clip(s) give {len(train_names) - len(validation_names)} "
                f"training and {len(heldout_names)} held-out clips under the {rule!r} split; the data "
                "needs clips of several styles and contents (the 56-file subset or the full release)"
            )
        where = {Path(n).stem: "heldout" for n in heldout_names} | {Path(n).stem: "validation" for n in validation_names}
        clip_split = np.array([where.get(s, "train") for s in stems])
        styles = np.array([p.style_label for p in parsed], np.int64)
        contents = np.array([p.content_label for p in parsed], np.int64)
        sets = {name: window_clips(clips, styles, contents, np.flatnonzero(clip_split == name), quaternion_signs)
                for name in SPLITS}
        normalizer = Normalizer.fit(sets["train"].windows, std_floor)
        return cls(
            clip_names=stems, clips=clips, clip_styles=styles, clip_contents=contents, clip_split=clip_split,
            train=sets["train"], validation=sets["validation"], heldout=sets["heldout"], normalizer=normalizer,
            split_rule=rule, data_hash=data_hash, source=source, quaternion_signs=quaternion_signs,
        )

    def __repr__(self) -> str:
        middle = f" / {len(self.validation)} validation" if self.has_validation else ""
        return (f"PreparedData({len(self.clip_names)} clips, {len(self.train)} train{middle} / "
                f"{len(self.heldout)} held-out windows, split {self.split_rule!r})")

    def windows(self, split: str) -> WindowSet:
        """The ``WindowSet`` of ``"train"``, ``"validation"`` or ``"heldout"``."""
        if split not in SPLITS:
            raise DataError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
        if split == "validation" and not self.has_validation:
            raise DataError("this data has no validation split; prepare it with validation=True "
                            "(`smlib prepare --validation`)")
        return getattr(self, split)

    def dataset(self, split: str = "train") -> XiaDataset:
        """The ``XiaDataset`` of the ``"train"``, ``"validation"`` or ``"heldout"`` windows."""
        return XiaDataset(self.windows(split), self.normalizer)

    def counts(self) -> dict[str, dict[str, int]]:
        """Per split: number of clips, windows (and unpadded ones), and windows per content class."""
        result = {}
        for split in SPLITS:
            if split == "validation" and not self.has_validation:
                continue
            windows: WindowSet = getattr(self, split)
            row = {"clips": int((self.clip_split == split).sum()), "windows": len(windows),
                   "unpadded": int((~windows.padded).sum())}
            row |= {c: int((windows.contents == i).sum()) for i, c in enumerate(CONTENTS)}
            result[split] = row
        return result

    def summary(self) -> str:
        """A small table of the per-split counts."""
        header = ["split", "clips", "windows", "unpadded", *CONTENTS]
        title = (
            f"{len(self.clip_names)} clips from {self.source or 'memory'}, split rule "
            f"{self.split_rule!r}, {len(self.normalizer.active)} active rotation channels, "
            f"std floor {self.normalizer.std_floor:g}"
        )
        lines = [title, " ".join(f"{h:>10}" for h in header)]
        for split, row in self.counts().items():
            lines.append(" ".join(f"{v:>10}" for v in [split, *row.values()]))
        return "\n".join(lines)

    def save(self, path: str | os.PathLike) -> Path:
        """Write an ``.npz`` (no pickles) atomically."""
        arrays: dict[str, np.ndarray] = {
            "format_version": np.asarray(self.format_version),
            "data_hash": np.asarray(self.data_hash),
            "split_rule": np.asarray(self.split_rule),
            "source": np.asarray(self.source),
            "quaternion_signs": np.asarray(self.quaternion_signs),
            "clip_names": np.asarray(self.clip_names),
            "clip_lengths": np.array([len(c) for c in self.clips], np.int64),
            "clip_features": np.concatenate(self.clips),
            "clip_styles": self.clip_styles,
            "clip_contents": self.clip_contents,
            "clip_split": np.asarray(self.clip_split),
        }
        for split in SPLITS:
            for key in WINDOW_FIELDS:
                arrays[f"{split}_{key}"] = getattr(getattr(self, split), key)
        arrays |= {f"normalizer_{k}": v for k, v in self.normalizer.to_dict().items()}
        return atomic_write(path, lambda handle: np.savez(handle, **arrays))

    @classmethod
    def load(cls, path: str | os.PathLike) -> PreparedData:
        """Read a prepared ``.npz``; DataError if it is corrupt or from another format version."""
        try:
            with np.load(path, allow_pickle=False) as npz:
                arrays = {key: npz[key] for key in npz.files}
        except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
            raise DataError(f"{path}: not a readable prepared .npz ({error})") from None
        version = int(arrays.get("format_version", -1))
        if version != PREPARED_FORMAT:
            raise DataError(
                f"{path}: prepared with format version {version}, this smlib reads version "
                f"{PREPARED_FORMAT}; rerun `smlib prepare`"
            )
        try:
            sets = {split: WindowSet(*(arrays[f"{split}_{k}"] for k in WINDOW_FIELDS)) for split in SPLITS}
            stats = {k: arrays[f"normalizer_{k}"] for k in ("mean", "std", "constant", "std_floor",
                                                           "root_velocity_std", "local_velocity_std")}
            clips = np.split(arrays["clip_features"], np.cumsum(arrays["clip_lengths"])[:-1])
            return cls(
                clip_names=[str(n) for n in arrays["clip_names"]], clips=clips,
                clip_styles=arrays["clip_styles"], clip_contents=arrays["clip_contents"],
                clip_split=arrays["clip_split"].astype(str), train=sets["train"],
                validation=sets["validation"], heldout=sets["heldout"], normalizer=Normalizer.from_dict(stats),
                split_rule=str(arrays["split_rule"]), data_hash=str(arrays["data_hash"]),
                source=str(arrays["source"]), quaternion_signs=str(arrays["quaternion_signs"]),
                format_version=version,
            )
        except KeyError as error:
            raise DataError(f"{path}: prepared .npz lacks the array {error}") from None


def _input_files(src: Path) -> list[tuple[str, Any]]:
    """``(file name, reader of its bytes)`` for the clips of a folder or zip, sorted by name.

    In a folder with a ``labels.csv`` the names are the canonical Xia names of its labels
    (``xia.canonical_names``), and ``labels.csv`` itself is one of the files (so relabelling
    changes the data hash)."""
    if src.is_dir():
        paths = list_clips(src)
        if (src / LABELS_FILE).is_file():
            names = canonical_names(read_labels(src))
            files = sorted((names[p.name], p.read_bytes) for p in paths)
            return [(LABELS_FILE, (src / LABELS_FILE).read_bytes), *files]
        return [(p.name, p.read_bytes) for p in paths]
    try:
        with zipfile.ZipFile(src) as archive:
            members = [m for m in archive.namelist() if is_clip_file(m)]
    except zipfile.BadZipFile:
        raise DataError(f"{src}: not a readable zip file") from None
    by_name = {PurePosixPath(m).name: m for m in members}
    if not by_name:
        raise DataError(f"{src}: no .bvh files in this zip. {HOW_TO_GET_DATA}")
    if len(by_name) < len(members):
        raise DataError(f"{src}: two .bvh members share a file name; expected unique clip names")
    for name in by_name:
        try:
            parse_clip_name(name)
        except DataError as error:
            raise DataError(f"{src}: {error}") from None
    return [(name, partial(_read_member, src, by_name[name])) for name in sorted(by_name)]


def _read_member(src: Path, member: str) -> bytes:
    with zipfile.ZipFile(src) as archive:
        return archive.read(member)


def _hash_file(digest: Any, name: str, content: bytes) -> None:
    digest.update(f"{name}\0{len(content)}\0".encode())
    digest.update(content)


def data_hash(src: str | os.PathLike) -> str:
    """sha256 over the sorted clip file names and their bytes (a folder and its zip agree)."""
    digest = hashlib.sha256()
    for name, read in _input_files(_existing(src)):
        _hash_file(digest, name, read())
    return digest.hexdigest()


def _existing(src: str | os.PathLike) -> Path:
    src = Path(src).expanduser()
    if not src.exists():
        raise DataError(f"{src}: no such file or folder. {HOW_TO_GET_DATA}")
    if src.is_file() and src.suffix not in (".zip", ".npz"):
        raise DataError(f"{src}: expected a folder of .bvh files, a .zip or a prepared .npz")
    return src


def _is_npz(src: Path) -> bool:
    return src.is_file() and src.suffix == ".npz"


def _read_features(src: Path, progress: bool) -> tuple[list[str], list[np.ndarray], str]:
    """Features ``[T, 132]`` at 30 fps of every clip in a folder or zip (``clips.read_clip``: any
    frame rate, joint names and bone lengths on the CMU topology), plus the inputs' hash."""
    from smlib.clips import read_clip

    digest = hashlib.sha256()
    names, clips = [], []
    files = _input_files(src)
    original = {}
    if src.is_dir() and (src / LABELS_FILE).is_file():
        original = {canonical: name for name, canonical in canonical_names(read_labels(src)).items()}
    with tempfile.TemporaryDirectory() as scratch:
        for name, read in tqdm(files, desc=f"reading {src.name}", disable=not progress):
            content = read()
            _hash_file(digest, name, content)
            if name == LABELS_FILE:
                continue
            if src.is_dir():
                clips.append(read_clip(src / original.get(name, name)).features)
            else:  # the reader wants a file: unpack the zip member, blame the zip on error
                path = Path(scratch) / name
                path.write_bytes(content)
                try:
                    clips.append(read_clip(path).features)
                except BVHError as error:
                    message = str(error).split(": ", 1)[-1]
                    raise BVHError(f"{src}:{name}", message, error.line) from None
                path.unlink()
            names.append(name)
    return names, clips, digest.hexdigest()


def prepare(
    src: str | os.PathLike,
    out: str | os.PathLike | None = None,
    progress: bool = True,
    *,
    split: str = "auto",
    validation: bool = False,
    std_floor: float = DEFAULT_STD_FLOOR,
    quaternion_signs: str = "continuous",
) -> PreparedData:
    """Build ``PreparedData`` from a BVH folder, ``mocap_xia.zip`` or an existing ``.npz``.

    Writes it to ``out`` when given. A ``.npz`` source is loaded as it is (its split and
    normaliser were fixed when it was prepared).
    """
    src = _existing(src)
    if _is_npz(src):
        data = PreparedData.load(src)
    else:
        names, clips, digest = _read_features(src, progress)
        data = PreparedData.from_clips(
            names, clips, split=split, validation=validation, std_floor=std_floor, data_hash=digest,
            source=src.name, quaternion_signs=quaternion_signs,
        )
    if out is not None:
        data.save(out)
    return data


def load_dataset(
    path: str | os.PathLike | None = None,
    *,
    split: str = "auto",
    validation: bool = False,
    std_floor: float = DEFAULT_STD_FLOOR,
    quaternion_signs: str = "continuous",
    progress: bool = True,
    cache_dir: str | os.PathLike | None = None,
) -> PreparedData:
    """Prepared data from a folder, zip or ``.npz`` (default: ``ensure_xia()``).

    Folders and zips are prepared once and cached as ``<cache_dir>/<hash>-<settings>.npz``
    (default ``~/.cache/smlib/prepared``); new or changed input files give a new hash and so a
    rebuild. ``validation=True`` carves the validation clips out of the training clips
    (``xia.validation_split``): use it while making recipe decisions.
    """
    src = _existing(ensure_xia() if path is None else path)
    if _is_npz(src):
        return PreparedData.load(src)
    if split not in SPLIT_RULES:
        raise DataError(f"unknown split rule {split!r}; expected one of {', '.join(SPLIT_RULES)}")
    if quaternion_signs not in QUATERNION_SIGNS:
        raise DataError(f"quaternion_signs={quaternion_signs!r}; expected one of {QUATERNION_SIGNS}")
    digest = data_hash(src)
    folder = Path(cache_dir) if cache_dir is not None else config.DEFAULT_CACHE / "prepared"
    signs = "" if quaternion_signs == "continuous" else f"-{quaternion_signs}"
    held = "-validation" if validation else ""
    cached = folder / f"{digest[:20]}-{split}{held}-floor{std_floor:g}{signs}-v{PREPARED_FORMAT}.npz"
    if cached.exists():
        try:
            data = PreparedData.load(cached)
            if data.data_hash == digest:
                return data
        except DataError:
            pass  # stale or damaged cache: rebuild it
    return prepare(src, cached, progress, split=split, validation=validation, std_floor=std_floor,
                   quaternion_signs=quaternion_signs)
