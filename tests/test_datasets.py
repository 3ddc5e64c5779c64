"""Tests of posegraph_lesson.core.datasets: the registry, the lookup order, and downloads.

Downloads are tested against an HTTP server on 127.0.0.1 serving a tmp folder; a guard makes
any attempt to reach another host fail the test, so nothing here touches the internet.
"""

from __future__ import annotations

import functools
import hashlib
import os
import re
import shutil
import sys
import threading
import urllib.parse
import urllib.request
from dataclasses import replace
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest

from posegraph_lesson import datasets
from posegraph_lesson.core.io import read_graph

_ENV = os.environ.get("POSEGRAPH_LESSON_DATA")
DATA_DIR = Path(_ENV) if _ENV and Path(_ENV).is_dir() else None
SKIP_REASON = (
    "real maps not found: set POSEGRAPH_LESSON_DATA to the shared datasets folder "
    "(`make pytest` does) to run the real-file tests"
)
GRAPHS = ["intel", "m3500", "m3500a", "csail", "fr079", "city10000", "ring", "ring_groundtruth"]


def sha256(file: Path) -> str:
    return hashlib.sha256(file.read_bytes()).hexdigest()


@pytest.fixture(autouse=True)
def isolated(monkeypatch, tmp_path):
    """No test reads the user's cache or the real data folder unless it asks, or reaches the internet.

    Returns the list of URLs opened (all on 127.0.0.1).
    """
    monkeypatch.delenv("POSEGRAPH_LESSON_DATA", raising=False)
    monkeypatch.setenv("POSEGRAPH_LESSON_CACHE", str(tmp_path / "cache"))
    opened: list[str] = []
    real_urlopen = urllib.request.urlopen

    def guarded_urlopen(url, *args, **kwargs):
        full = url if isinstance(url, str) else url.full_url
        host = urllib.parse.urlsplit(full).hostname
        if host not in ("127.0.0.1", "localhost"):
            raise AssertionError(f"a test tried to reach the internet: {full}")
        opened.append(full)
        return real_urlopen(url, *args, **kwargs)

    monkeypatch.setattr(urllib.request, "urlopen", guarded_urlopen)
    return opened


# --------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------


def test_available_names():
    assert datasets.available() == GRAPHS
    assert set(GRAPHS) | {"m3500_groundtruth"} == set(datasets.REGISTRY)


def test_registry_entries_are_pinned_raw_github_urls():
    for entry in datasets.REGISTRY.values():
        assert re.fullmatch(
            r"https://raw\.githubusercontent\.com/[\w.-]+/[\w.-]+/[0-9a-f]{40}/\S+", entry.url
        )
        assert re.fullmatch(r"[0-9a-f]{64}", entry.sha256)
    assert datasets.info("ring").url == (
        "https://raw.githubusercontent.com/OpenSLAM-org/openslam_vertigo/"
        "e57e88cbc1756070f37c6c32f87be947e7a72bb8/datasets/ring/originalDataset/ring.g2o"
    )


def test_registry_matches_the_data_readme():
    readme = None if DATA_DIR is None else DATA_DIR / "README.md"
    if readme is None or not readme.is_file():
        pytest.skip(SKIP_REASON)
    by_file = {e.filename: e for e in datasets.REGISTRY.values()}
    rows = [
        line for line in readme.read_text().splitlines() if re.match(r"\| [\w.]+\.(g2o|graph|dat) \|", line)
    ]
    assert len(rows) == len(by_file) == 9
    for row in rows:
        cells = [c.strip() for c in row.strip("|").split("|")]
        filename, source, commit, v, e, sha = cells[0], cells[1], cells[2], cells[3], cells[4], cells[-1]
        repo, path = (s.strip() for s in source.split(":", 1))
        entry = by_file[filename]
        assert entry.url == f"https://raw.githubusercontent.com/{repo}/{commit}/{path}"
        assert entry.sha256 == sha
        assert entry.n_vertices == int(re.sub(r"\D", "", v))
        assert entry.n_edges == (0 if e == "–" else int(e))


def test_shared_files_match_their_sha256():
    if DATA_DIR is None:
        pytest.skip(SKIP_REASON)
    for entry in datasets.REGISTRY.values():
        assert sha256(DATA_DIR / entry.filename) == entry.sha256, entry.filename


@pytest.mark.parametrize("call", [datasets.path, datasets.load, datasets.info, datasets.download])
def test_unknown_name_lists_the_known_names(call):
    with pytest.raises(
        ValueError, match="unknown dataset 'nope'; known names: intel, m3500, .*ring_groundtruth"
    ):
        call("nope")


def test_ground_truth_file_is_not_a_graph():
    with pytest.raises(ValueError, match="not a pose graph; use ground_truth"):
        datasets.load("m3500_groundtruth")
    with pytest.raises(
        ValueError, match="no ground truth for 'intel'; there is ground truth for: m3500, ring"
    ):
        datasets.ground_truth("intel")


# --------------------------------------------------------------------------------------------
# Lookup order: data folder, cache, download
# --------------------------------------------------------------------------------------------


def test_data_folder_comes_first(monkeypatch, isolated):
    if DATA_DIR is None:
        pytest.skip(SKIP_REASON)
    monkeypatch.setenv("POSEGRAPH_LESSON_DATA", str(DATA_DIR))
    for name in datasets.REGISTRY:
        assert datasets.path(name) == DATA_DIR / datasets.info(name).filename
    g = datasets.load("ring")
    assert g.name == "ring" and g.n_poses == 434
    gt = datasets.ground_truth("m3500")
    assert gt.shape == (3500, 3)
    assert datasets.ground_truth("ring").shape == (434, 3)
    assert isolated == []  # nothing downloaded


def test_data_folder_copy_is_trusted_without_checksum(monkeypatch, tmp_path):
    folder = tmp_path / "data"
    folder.mkdir()
    (folder / "ring.g2o").write_text("VERTEX_SE2 0 0 0 0\n")
    monkeypatch.setenv("POSEGRAPH_LESSON_DATA", str(folder))
    assert datasets.load("ring").n_poses == 1


def test_missing_data_folder_is_a_clear_error(monkeypatch, tmp_path):
    missing = tmp_path / "no-such-folder"
    monkeypatch.setenv("POSEGRAPH_LESSON_DATA", str(missing))
    with pytest.raises(
        FileNotFoundError, match=f"POSEGRAPH_LESSON_DATA is set to '{re.escape(str(missing))}'"
    ):
        datasets.path("ring")


def test_user_cache_dir(monkeypatch, tmp_path):
    assert datasets.user_cache_dir() == tmp_path / "cache"  # POSEGRAPH_LESSON_CACHE (fixture)
    monkeypatch.delenv("POSEGRAPH_LESSON_CACHE")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert datasets.user_cache_dir() == tmp_path / "xdg" / "posegraph_lesson"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert datasets.user_cache_dir() == tmp_path / "home" / ".cache" / "posegraph_lesson"
    monkeypatch.setattr(sys, "platform", "win32")
    monkeypatch.setenv("LOCALAPPDATA", str(tmp_path / "local"))
    assert datasets.user_cache_dir() == tmp_path / "local" / "posegraph_lesson"


# --------------------------------------------------------------------------------------------
# Downloads from a local HTTP server
# --------------------------------------------------------------------------------------------


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args):  # keep the test output clean
        pass


class LocalServer:
    """http.server on 127.0.0.1 (free port) serving ``root`` in a thread."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.httpd = ThreadingHTTPServer(
            ("127.0.0.1", 0), functools.partial(_QuietHandler, directory=str(root))
        )
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}"
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()
        self.running = True

    def stop(self) -> None:
        if self.running:
            self.httpd.shutdown()
            self.httpd.server_close()
            self.thread.join()
            self.running = False


@pytest.fixture
def server(tmp_path):
    root = tmp_path / "www"
    root.mkdir()
    srv = LocalServer(root)
    yield srv
    srv.stop()


@pytest.fixture
def served_ring(server, monkeypatch, tmp_path):
    """The server holds ring.g2o and the registry's "ring" entry points at it.

    The file is the real ring.g2o when the shared folder is there (same sha256 as registered),
    else a small synthetic graph whose sha256 is patched in.
    """
    target = server.root / "ring.g2o"
    if DATA_DIR is not None and (DATA_DIR / "ring.g2o").is_file():
        shutil.copyfile(DATA_DIR / "ring.g2o", target)
        assert sha256(target) == datasets.info("ring").sha256
    else:
        text = "".join(f"VERTEX_SE2 {k} {k} 0 0\n" for k in range(5))
        text += "".join(f"EDGE_SE2 {k} {k + 1} 1 0 0 1 0 0 1 0 1\n" for k in range(4))
        target.write_text(text)
    entry = replace(datasets.info("ring"), url=f"{server.url}/ring.g2o", sha256=sha256(target))
    monkeypatch.setitem(datasets._FILES, "ring", entry)
    return target


def cache_files(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


def test_download_verifies_and_stores(served_ring, tmp_path, isolated):
    cache = tmp_path / "other-cache"
    p = datasets.download("ring", cache_dir=cache)
    assert p == cache / "ring.g2o"
    assert p.read_bytes() == served_ring.read_bytes()
    assert cache_files(cache) == ["ring.g2o"]  # no temporary file left behind
    assert isolated == [datasets.info("ring").url]


def test_download_url_override(served_ring, server, tmp_path, isolated):
    shutil.copyfile(served_ring, server.root / "mirror.g2o")
    p = datasets.download("ring", url=f"{server.url}/mirror.g2o", cache_dir=tmp_path / "c")
    assert sha256(p) == datasets.info("ring").sha256
    assert isolated == [f"{server.url}/mirror.g2o"]


def test_load_downloads_then_reuses_the_cache(served_ring, server, tmp_path, isolated):
    g = datasets.load("ring")
    assert g.name == "ring"
    assert (tmp_path / "cache" / "ring.g2o").is_file()
    assert len(isolated) == 1
    server.stop()  # no network from now on
    again = datasets.load("ring")
    np.testing.assert_array_equal(again.poses, g.poses)
    assert len(isolated) == 1  # served from the cache
    if DATA_DIR is not None and (DATA_DIR / "ring.g2o").is_file():
        np.testing.assert_array_equal(g.poses, read_graph(DATA_DIR / "ring.g2o").poses)


def test_data_folder_without_the_file_falls_back_to_cache(served_ring, monkeypatch, tmp_path, isolated):
    empty = tmp_path / "empty-data"
    empty.mkdir()
    monkeypatch.setenv("POSEGRAPH_LESSON_DATA", str(empty))
    assert datasets.path("ring") == tmp_path / "cache" / "ring.g2o"
    assert len(isolated) == 1


def test_checksum_mismatch_keeps_nothing(served_ring, tmp_path):
    served_ring.write_bytes(served_ring.read_bytes() + b"# tampered\n")
    actual = sha256(served_ring)
    entry = datasets.info("ring")
    cache = tmp_path / "cache"
    with pytest.raises(ValueError) as info:
        datasets.download("ring", cache_dir=cache)
    msg = str(info.value)
    assert "checksum mismatch" in msg and entry.url in msg
    assert f"expected sha256 {entry.sha256}" in msg and f"got {actual}" in msg
    assert cache_files(cache) == []
    with pytest.raises(ValueError, match="checksum mismatch"):
        datasets.path("ring")  # the same through the lookup
    assert cache_files(cache) == []


def test_corrupt_cache_is_downloaded_again(served_ring, tmp_path, isolated):
    cache = tmp_path / "cache"
    cache.mkdir()
    (cache / "ring.g2o").write_text("VERTEX_SE2 0 0 0 0\n")  # truncated / edited copy
    with pytest.warns(UserWarning, match="does not match its sha256; downloading it again"):
        p = datasets.path("ring")
    assert sha256(p) == datasets.info("ring").sha256
    assert len(isolated) == 1
    assert cache_files(cache) == ["ring.g2o"]


def test_http_404_is_a_clear_error(served_ring, server, tmp_path):
    url = f"{server.url}/missing.g2o"
    cache = tmp_path / "c404"
    with pytest.raises(datasets.DownloadError) as info:
        datasets.download("ring", url=url, cache_dir=cache)
    msg = str(info.value)
    assert url in msg and "HTTP 404" in msg and "POSEGRAPH_LESSON_DATA" in msg and "ring.g2o" in msg
    assert isinstance(info.value, OSError)
    assert cache_files(cache) == []


def test_unreachable_server_is_a_clear_error(served_ring, server, tmp_path):
    server.stop()
    with pytest.raises(datasets.DownloadError) as info:
        datasets.path("ring")  # not local, not cached: must download, and cannot
    msg = str(info.value)
    assert datasets.info("ring").url in msg and "POSEGRAPH_LESSON_DATA" in msg
    assert cache_files(tmp_path / "cache") == []


def test_optima_table():
    assert set(datasets.OPTIMA) <= set(datasets.available())
    assert datasets.optimum("m3500") == datasets.OPTIMA["m3500"] > 0
    with pytest.raises(TypeError):
        datasets.OPTIMA["m3500"] = 1.0  # read-only
    with pytest.raises(ValueError, match="no known optimum for 'm3500a'"):
        datasets.optimum("m3500a")
