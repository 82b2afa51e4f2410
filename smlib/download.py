"""Getting the Xia BVH files, each checked against its sha256.

Three sources:

- the 56-file public subset (the test split of the Aberman et al. release), one raw GitHub URL
  per file: ``download_subset(dest)``; ``base_url=`` or env ``SMLIB_XIA_URL`` points to a mirror;
- the full 572-file release ``mocap_xia.zip`` (from the deep-motion-editing README's links):
  ``extract_zip(zip, dest)`` unpacks its clips, ``rest.bvh`` skipped;
- a local copy: ``copy_from_dir(src, dest)``.

Command line: ``smlib download --dest DIR [--zip Z | --from-dir D | --base-url U]``
(``smlib.cli.download``; ``data_scripts/get_xia.py`` in a source checkout is the same command).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import urllib.error
import urllib.request
import zipfile
from importlib import resources
from pathlib import Path, PurePosixPath

from tqdm import tqdm

from smlib.errors import DataError

__all__ = [
    "XIA_COMMIT", "XIA_URL", "REST_FILE", "is_clip_file", "checksums", "sha256_file", "download_subset",
    "extract_zip", "copy_from_dir", "get_xia",
]

XIA_COMMIT = "d7c536df5e11c04c9a58a2a6cb62e1a7a7f5e7ce"
XIA_URL = (
    "https://raw.githubusercontent.com/yujiatay/deep-motion-editing/"
    f"{XIA_COMMIT}/style_transfer/data/xia_1_test/"
)
REST_FILE = "rest.bvh"


def is_clip_file(name: str) -> bool:
    """A ``.bvh`` clip path: not ``rest.bvh``, not hidden, not macOS zip metadata."""
    path = PurePosixPath(name)
    hidden = path.name.startswith(".") or "__MACOSX" in path.parts
    return path.suffix == ".bvh" and path.name != REST_FILE and not hidden


def checksums() -> dict[str, str]:
    """File name -> sha256 of the 56 subset files (package data ``xia_sha256.txt``)."""
    text = resources.files("smlib").joinpath("xia_sha256.txt").read_text()
    pairs = (line.split() for line in text.splitlines() if line and not line.startswith("#"))
    return {name: digest for digest, name in pairs}


def sha256_file(path: str | os.PathLike) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _check(path: Path, expected: str | None, origin: str) -> None:
    """DataError (and the file removed) when ``path`` does not hash to ``expected``."""
    if expected is None:
        return
    actual = sha256_file(path)
    if actual != expected:
        path.unlink()
        raise DataError(
            f"{origin}: sha256 {actual} does not match the expected {expected} for {path.name}; "
            "the file is corrupt or not the published version (pass verify=False / --no-verify "
            "to accept it)"
        )


def _install(source: Path, dest: Path, expected: str | None, origin: str) -> None:
    """Move ``source`` to ``dest`` once it has passed its checksum."""
    _check(source, expected, origin)
    os.replace(source, dest)


def download_subset(
    dest: str | os.PathLike,
    base_url: str | None = None,
    verify: bool = True,
    progress: bool = True,
    timeout: float = 60.0,
) -> Path:
    """Download the 56 subset files into ``dest`` (skipping those already there and intact).

    Every file is fetched to ``NAME.part``, checked against its sha256, then renamed, so ``dest``
    only ever holds verified files. All failures are collected into one DataError. The URL of a
    file is ``base_url + name``; ``base_url`` defaults to ``$SMLIB_XIA_URL``, else ``XIA_URL``.
    """
    url = base_url or os.environ.get("SMLIB_XIA_URL") or XIA_URL
    url = url if url.endswith("/") else url + "/"
    dest = Path(dest).expanduser()
    dest.mkdir(parents=True, exist_ok=True)
    failures = []
    for name, expected in tqdm(checksums().items(), desc="Xia subset", disable=not progress):
        target = dest / name
        if target.is_file() and (not verify or sha256_file(target) == expected):
            continue
        part = dest / f"{name}.part"
        try:
            with urllib.request.urlopen(url + name, timeout=timeout) as response:
                with open(part, "wb") as out:
                    shutil.copyfileobj(response, out)
            _install(part, target, expected if verify else None, url + name)
        except urllib.error.HTTPError as error:
            failures.append(f"{url + name}: HTTP {error.code} {error.reason}")
        except (urllib.error.URLError, OSError) as error:
            failures.append(f"{url + name}: {getattr(error, 'reason', error)}")
        except DataError as error:
            failures.append(str(error))
        finally:
            part.unlink(missing_ok=True)
    if failures:
        raise DataError(
            f"{len(failures)} of {len(checksums())} Xia files could not be fetched into {dest} (the first: "
            f"{failures[0]}); set SMLIB_XIA_URL / --base-url to a mirror, or use --from-dir / --zip."
        )
    return dest


def extract_zip(
    zip_path: str | os.PathLike, dest: str | os.PathLike, verify: bool = True, progress: bool = True
) -> Path:
    """Unpack the ``.bvh`` clips of ``mocap_xia.zip`` (any folder depth) flat into ``dest``.

    ``rest.bvh`` and other files are skipped; files named like a subset file are checked against
    its sha256 unless ``verify=False``.
    """
    zip_path, dest = Path(zip_path).expanduser(), Path(dest).expanduser()
    known = checksums() if verify else {}
    try:
        archive = zipfile.ZipFile(zip_path)
    except (OSError, zipfile.BadZipFile) as error:
        raise DataError(f"{zip_path}: not a readable zip file ({error})") from None
    with archive:
        members = [m for m in archive.infolist() if is_clip_file(m.filename) and not m.is_dir()]
        names = [PurePosixPath(m.filename).name for m in members]
        clips = list(zip(members, names))
        if not clips:
            raise DataError(f"{zip_path}: no .bvh clips in this zip")
        repeated = sorted({n for n in names if names.count(n) > 1})
        if repeated:
            raise DataError(f"{zip_path}: several members are named {', '.join(repeated)}")
        dest.mkdir(parents=True, exist_ok=True)
        for member, name in tqdm(clips, desc=zip_path.name, disable=not progress):
            part = dest / f"{name}.part"
            with archive.open(member) as source, open(part, "wb") as out:
                shutil.copyfileobj(source, out)
            try:
                _install(part, dest / name, known.get(name), f"{zip_path}:{member.filename}")
            finally:
                part.unlink(missing_ok=True)
    return dest


def copy_from_dir(src: str | os.PathLike, dest: str | os.PathLike, verify: bool = True) -> Path:
    """Copy the ``.bvh`` clips of a local folder into ``dest``, checking known checksums."""
    src, dest = Path(src).expanduser(), Path(dest).expanduser()
    if not src.is_dir():
        raise DataError(f"{src}: no such folder")
    paths = sorted(p for p in src.glob("*.bvh") if is_clip_file(p.name))
    if not paths:
        raise DataError(f"{src}: no .bvh files in this folder")
    known = checksums() if verify else {}
    dest.mkdir(parents=True, exist_ok=True)
    if src.resolve() == dest.resolve():
        for path in paths:
            if known.get(path.name) not in (None, sha256_file(path)):
                raise DataError(f"{path}: sha256 does not match the published {path.name}")
        return dest
    for path in paths:
        part = dest / f"{path.name}.part"
        shutil.copyfile(path, part)
        try:
            _install(part, dest / path.name, known.get(path.name), str(path))
        finally:
            part.unlink(missing_ok=True)
    return dest


def get_xia(
    dest: str | os.PathLike,
    zip_path: str | os.PathLike | None = None,
    from_dir: str | os.PathLike | None = None,
    base_url: str | None = None,
    verify: bool = True,
    progress: bool = True,
) -> Path:
    """Fill ``dest`` from a zip, a local folder or (default) the public URLs."""
    if zip_path is not None and from_dir is not None:
        raise DataError("give either a zip or a folder to copy from, not both")
    if zip_path is not None:
        return extract_zip(zip_path, dest, verify=verify, progress=progress)
    if from_dir is not None:
        return copy_from_dir(from_dir, dest, verify=verify)
    return download_subset(dest, base_url=base_url, verify=verify, progress=progress)
