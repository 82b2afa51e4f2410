"""smlib.download against a real HTTP server on 127.0.0.1 (never the internet), zips and folders."""

from __future__ import annotations

import functools
import shutil
import subprocess
import sys
import threading
import zipfile
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pytest

from smlib import cli, download, xia
from smlib.errors import DataError

ROOT = Path(__file__).resolve().parent.parent


class Server:
    """A threaded ``http.server`` on a free port serving ``folder``; counts the GET requests."""

    def __init__(self, folder: Path):
        self.requests: list[str] = []
        outer = self

        class Handler(SimpleHTTPRequestHandler):
            def log_message(self, *args):  # keep the test output clean
                pass

            def do_GET(self):
                outer.requests.append(self.path)
                super().do_GET()

        handler = functools.partial(Handler, directory=str(folder))
        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/xia"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join()


@pytest.fixture
def served(bvh_dir, tmp_path):
    """The shared BVH files under ``/xia/`` of a local server (a copy, so tests may damage it)."""
    folder = tmp_path / "www"
    shutil.copytree(bvh_dir, folder / "xia")
    server = Server(folder)
    yield server, folder / "xia"
    server.close()


def test_package_checksums_are_the_published_ones(reference_dir):
    sums = download.checksums()
    assert len(sums) == 56 and all(len(h) == 64 for h in sums.values())
    lines = (reference_dir / "SHA256SUMS").read_text().splitlines()
    published = {name: digest for digest, name in map(str.split, lines)}
    assert sums == published
    assert download.XIA_URL.endswith(f"{download.XIA_COMMIT}/style_transfer/data/xia_1_test/")


def test_download_verifies_and_skips_intact_files(served, tmp_path):
    server, _ = served
    dest = download.download_subset(tmp_path / "dest", base_url=server.url, progress=False)
    files = sorted(p.name for p in dest.iterdir())
    assert files == sorted(download.checksums()) and len(server.requests) == 56
    assert all(download.sha256_file(dest / n) == h for n, h in download.checksums().items())
    (dest / "old_13_000.bvh").write_text("damaged")
    (dest / "sexy_22_000.bvh").unlink()
    download.download_subset(dest, base_url=server.url + "/", progress=False)
    assert sorted(server.requests[56:]) == ["/xia/old_13_000.bvh", "/xia/sexy_22_000.bvh"]
    assert download.sha256_file(dest / "old_13_000.bvh") == download.checksums()["old_13_000.bvh"]


def test_a_corrupted_download_is_rejected_by_its_checksum(served, tmp_path):
    server, folder = served
    with open(folder / "proud_16_000.bvh", "a") as handle:
        handle.write("0.0\n")
    dest = tmp_path / "dest"
    with pytest.raises(DataError) as error:
        download.download_subset(dest, base_url=server.url, progress=False)
    message = str(error.value)
    assert "1 of 56" in message and "proud_16_000.bvh" in message
    assert "sha256" in message and download.checksums()["proud_16_000.bvh"] in message
    assert not (dest / "proud_16_000.bvh").exists() and not list(dest.glob("*.part"))
    assert len(list(dest.glob("*.bvh"))) == 55


def test_missing_files_and_dead_servers_give_one_clear_error(served, tmp_path):
    server, folder = served
    (folder / "angry_01_000.bvh").unlink()
    with pytest.raises(DataError, match=r"(?s)1 of 56.*angry_01_000.bvh: HTTP 404.*SMLIB_XIA_URL"):
        download.download_subset(tmp_path / "a", base_url=server.url, progress=False)
    with pytest.raises(DataError, match=r"56 of 56 Xia files could not be fetched"):
        download.download_subset(tmp_path / "b", base_url="http://127.0.0.1:1/", progress=False)


def test_base_url_from_the_environment(served, tmp_path, monkeypatch):
    server, _ = served
    monkeypatch.setenv("SMLIB_XIA_URL", server.url)
    download.download_subset(tmp_path / "dest", progress=False)
    assert len(server.requests) == 56 and all(r.startswith("/xia/") for r in server.requests)


def test_ensure_xia_downloads_once_into_its_folder(served, tmp_path, monkeypatch):
    server, _ = served
    monkeypatch.delenv("SMLIB_DATA", raising=False)
    monkeypatch.setenv("SMLIB_XIA_URL", server.url)
    dest = tmp_path / "cache" / "bvh"
    assert xia.ensure_xia(dest) == dest and len(list(dest.glob("*.bvh"))) == 56
    assert xia.ensure_xia(dest) == dest and len(server.requests) == 56
    monkeypatch.setenv("SMLIB_XIA_URL", "http://127.0.0.1:1/")
    with pytest.raises(DataError, match=r"(?s)could not be fetched.*smlib download.*mocap_xia.zip"):
        xia.ensure_xia(tmp_path / "other")


def make_zip(path: Path, files: dict[str, bytes]) -> Path:
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in files.items():
            archive.writestr(name, content)
    return path


def test_extract_zip_takes_the_clips_and_skips_rest(bvh_dir, tmp_path):
    real = {n: (bvh_dir / n).read_bytes() for n in ("angry_13_000.bvh", "sexy_01_002.bvh")}
    files = {f"mocap_xia/{n}": b for n, b in real.items()}
    files |= {"mocap_xia/rest.bvh": b"HIERARCHY", "mocap_xia/README.txt": b"hi",
              "__MACOSX/mocap_xia/._sexy_01_002.bvh": b"metadata",
              "mocap_xia/deep/angry_02_007.bvh": b"not in the subset: not checked"}
    archive = make_zip(tmp_path / "mocap_xia.zip", files)
    dest = download.extract_zip(archive, tmp_path / "out", progress=False)
    assert sorted(p.name for p in dest.iterdir()) == ["angry_02_007.bvh", "angry_13_000.bvh",
                                                      "sexy_01_002.bvh"]
    assert (dest / "sexy_01_002.bvh").read_bytes() == real["sexy_01_002.bvh"]


def test_extract_zip_rejects_a_corrupted_known_clip(tmp_path):
    archive = make_zip(tmp_path / "bad.zip", {"x/old_18_000.bvh": b"garbage"})
    with pytest.raises(DataError, match=r"bad.zip:x/old_18_000.bvh: sha256 .* old_18_000.bvh"):
        download.extract_zip(archive, tmp_path / "out", progress=False)
    assert not list((tmp_path / "out").iterdir())
    download.extract_zip(archive, tmp_path / "out", verify=False, progress=False)
    assert (tmp_path / "out" / "old_18_000.bvh").read_bytes() == b"garbage"
    (tmp_path / "empty.zip").write_bytes(b"PK")
    with pytest.raises(DataError, match="empty.zip: not a readable zip"):
        download.extract_zip(tmp_path / "empty.zip", tmp_path / "out")


def test_copy_from_dir_checks_known_files(bvh_dir, tmp_path):
    dest = download.copy_from_dir(bvh_dir, tmp_path / "copy")
    assert len(list(dest.glob("*.bvh"))) == 56
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "neutral_22_000.bvh").write_text("garbage")
    with pytest.raises(DataError, match=r"neutral_22_000.bvh: sha256"):
        download.copy_from_dir(bad, tmp_path / "copy2")
    with pytest.raises(DataError, match="no such folder"):
        download.copy_from_dir(tmp_path / "absent", tmp_path / "copy3")


def test_get_xia_script_and_cli(served, bvh_dir, tmp_path, capsys):
    server, _ = served
    assert cli.main(["download", "--dest", str(tmp_path / "a"), "--base-url", server.url, "--quiet"]) == 0
    assert "56 BVH files" in capsys.readouterr().out
    assert cli.main(["download", "--dest", str(tmp_path / "b"), "--from-dir", str(tmp_path / "no")]) == 1
    assert "no such folder" in capsys.readouterr().err
    script = [str(ROOT / "data_scripts" / "get_xia.py")]
    for folder, command in (("c", script), ("d", ["-m", "smlib", "download"])):
        args = [sys.executable, *command, "--dest", str(tmp_path / folder), "--from-dir", str(bvh_dir)]
        result = subprocess.run(args + ["--quiet"], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0, result.stderr
        assert len(list((tmp_path / folder).glob("*.bvh"))) == 56
