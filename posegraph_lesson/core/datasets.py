"""The course's real 2D pose-graph maps: where they come from, and how to get them.

Every file is an unmodified copy of a file in a public GitHub repository, pinned to a commit
and a sha256 (see :data:`REGISTRY`). :func:`path` finds a file in this order:

1. the folder named by the environment variable ``POSEGRAPH_LESSON_DATA``, if set and the file
   is there (a local copy is trusted as it is; the folder itself must exist);
2. the user cache: ``POSEGRAPH_LESSON_CACHE`` if set, else ``$XDG_CACHE_HOME/posegraph_lesson``
   or ``~/.cache/posegraph_lesson`` (on Windows ``%LOCALAPPDATA%\\posegraph_lesson``), if the
   cached copy still matches its sha256;
3. a download from the public URL into the cache (checked against the sha256 first).

Examples
--------
>>> from posegraph_lesson import datasets
>>> datasets.available()
['intel', 'm3500', 'm3500a', 'csail', 'fr079', 'city10000', 'ring', 'ring_groundtruth']
>>> g = datasets.load("ring")                      # doctest: +SKIP
>>> gt = datasets.ground_truth("m3500")            # doctest: +SKIP  (3500, 3) poses
>>> datasets.optimum("m3500")                      # best known F from the file's guess
137.912951
"""

from __future__ import annotations

import hashlib
import http.client
import os
import sys
import tempfile
import urllib.error
import urllib.request
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from .graph import PoseGraph
from .io import read_graph, read_poses

__all__ = [
    "OPTIMA",
    "REGISTRY",
    "DataFile",
    "DownloadError",
    "available",
    "download",
    "ground_truth",
    "info",
    "load",
    "optimum",
    "path",
    "user_cache_dir",
]

DATA_ENV = "POSEGRAPH_LESSON_DATA"
CACHE_ENV = "POSEGRAPH_LESSON_CACHE"
#: Seconds to wait for the server before a download gives up.
TIMEOUT = 60.0


@dataclass(frozen=True)
class DataFile:
    """One registered file.

    Attributes
    ----------
    filename : str
        Name of the file in the data folder and the cache.
    url : str
        Public address ``https://raw.githubusercontent.com/OWNER/REPO/COMMIT/PATH``.
    sha256 : str
        Hex digest of the exact bytes.
    n_vertices, n_edges : int
        Counts of VERTEX and EDGE lines (for a pose list: lines, and 0).
    description : str
        One line on what the file is and where it is from.
    """

    filename: str
    url: str
    sha256: str
    n_vertices: int
    n_edges: int
    description: str


def _raw(repo: str, commit: str, path: str) -> str:
    return f"https://raw.githubusercontent.com/{repo}/{commit}/{path}"


_VERTIGO = ("OpenSLAM-org/openslam_vertigo", "e57e88cbc1756070f37c6c32f87be947e7a72bb8")
_NANO_PGO = ("gisbi-kim/nano-pgo", "b85562f0acda4d3e556f5b2d27c14156336df75b")

# Sources, commits, counts and checksums from the data folder's README (checked by the tests).
_FILES: dict[str, DataFile] = {
    "intel": DataFile(
        "intel.g2o",
        _raw(
            "AtsushiSakai/PythonRobotics",
            "b38c510e083d69a5755d98d0680bd50f3d9a91fa",
            "SLAM/GraphBasedSLAM/data/input_INTEL.g2o",
        ),
        "e648e42b1f24ab01cce76f56c8d8dad0b606f712afe2b92356bf26f195c602be",
        1228,
        1483,
        "Intel Research Lab (g2o); very ill-conditioned information matrices. Courtesy of Luca Carlone.",
    ),
    "m3500": DataFile(
        "m3500.g2o",
        _raw(*_NANO_PGO, "data/input_M3500_g2o.g2o"),
        "1883593980e602b11bd0ba95799c969e59ee8a6892bdb2a3a48f495459efe9d8",
        3500,
        5453,
        "Manhattan world M3500 (g2o), simulated by Edwin Olson (Olson, Leonard, Teller, ICRA 2006).",
    ),
    "m3500a": DataFile(
        "m3500a.g2o",
        _raw("memorydump85/pyslam", "cd6b3ba39efd5ad334797719ec65b3be848ea94c", "datasets/M3500a.g2o"),
        "34deb00c3ff7206048d805c612c545cd8764ac3a7fd933a4ee2d3419fc3a0b8f",
        3500,
        5453,
        "M3500 with extra orientation noise (about 0.1 rad): odometry is a poor initial guess (g2o).",
    ),
    "csail": DataFile(
        "csail.graph",
        _raw(*_NANO_PGO, "data/CSAIL_P_toro.graph"),
        "fcf4de76b262e7f58ea64b8c5db806fec926a519d2f5d85fcc9c553f8f82fa98",
        1045,
        1172,
        "MIT CSAIL building (TORO format, VERTEX2/EDGE2). From lucacarlone.mit.edu/datasets.",
    ),
    "fr079": DataFile(
        "fr079.graph",
        _raw(*_NANO_PGO, "data/FR079_P_toro.graph"),
        "ba53624ae4ed843258359c8e5713e7456943b6daf2e4a17b800a90e170d7e659",
        989,
        1217,
        "Freiburg building 079 (TORO format, VERTEX2/EDGE2). From lucacarlone.mit.edu/datasets.",
    ),
    "city10000": DataFile(
        "city10000.g2o",
        _raw(*_VERTIGO, "datasets/city10000/originalDataset/city10000.g2o"),
        "df5988994339e990be198a36e7f640e31a5a1b26df3ed400363fafc49d5ca630",
        10000,
        20687,
        "Simulated city, 10000 poses (g2o), by Hordur Johannsson and Michael Kaess (iSAM2, IJRR 2012).",
    ),
    "ring": DataFile(
        "ring.g2o",
        _raw(*_VERTIGO, "datasets/ring/originalDataset/ring.g2o"),
        "786a004adc98e7a530d3ba3c11200f7d8ba6cad6ca59929d64e1cbbf164d49aa",
        434,
        459,
        "Ring (g2o) from Vertigo (Suenderhauf, ICRA 2013); odometry initial guess.",
    ),
    "ring_groundtruth": DataFile(
        "ring_groundtruth.g2o",
        _raw(*_VERTIGO, "datasets/ring/groundTruth/ring.g2o"),
        "7201bbf248670d71bd919062a806efa95589d01c26d1d1a12cee83f16f130a05",
        434,
        459,
        "The ring graph with ground-truth vertices (its edges are noise-free).",
    ),
    "m3500_groundtruth": DataFile(
        "m3500_groundtruth_poses.dat",
        _raw(*_VERTIGO, "datasets/manhattan/groundTruth/manhattanOlson3500_nodes_groundTruth.dat"),
        "8512b270849f2571ace2f5fac486d3ee9b686e8334c7c55a6f96c2025a413181",
        3500,
        0,
        "Ground-truth poses of M3500: one 'x y theta' per line, line k is vertex k-1 (not a graph).",
    ),
}

#: Every registered file by name (read-only). The pose graphs are :func:`available`.
REGISTRY: Mapping[str, DataFile] = MappingProxyType(_FILES)

_GRAPHS = ("intel", "m3500", "m3500a", "csail", "fr079", "city10000", "ring", "ring_groundtruth")
# Ground truth of a graph: ("poses", file) for a pose list, ("graph", name) for a graph's vertices.
_GROUND_TRUTH = {"m3500": ("poses", "m3500_groundtruth"), "ring": ("graph", "ring_groundtruth")}


# The best known minimum of the lesson's objective F (error="lesson", the file's FIX pose or pose 0
# anchored) reached from each graph's own initial guess (its VERTEX lines), six decimals. Each value is
# reached by both of this package's solvers (Gauss-Newton and Levenberg-Marquardt) and confirmed by an
# independent solver of the same objective: g2o's Gauss-Newton (EdgeSE2 is the lesson's error; its chi2 is
# F), run through posegraph_lesson.analysis.peers.g2o_optimize, lands on the same six decimals for every entry.
# GTSAM minimises the log-map error, a different objective, so it cannot confirm these numbers.
# m3500a has no entry: from its file's guess the solvers do not converge to one minimum.
_OPTIMA = {
    "intel": 215.830235,
    "m3500": 137.912951,
    "csail": 38.956286,
    "fr079": 37.599116,
    "city10000": 511.985164,
    "ring": 11.163101,
}
#: Best known optimum F of the lesson's objective from each graph's own initial guess (read-only).
OPTIMA: Mapping[str, float] = MappingProxyType(_OPTIMA)


def optimum(name: str) -> float:
    """The best known optimum F of graph ``name`` from its own initial guess (:data:`OPTIMA`).

    Raises
    ------
    ValueError
        For a name without a known optimum, listing those with one.
    """
    if name not in OPTIMA:
        raise ValueError(f"no known optimum for {name!r}; known for: {', '.join(OPTIMA)}")
    return OPTIMA[name]


class DownloadError(OSError):
    """A dataset could not be downloaded (network error, HTTP error)."""


def available() -> list[str]:
    """Names of the pose graphs that :func:`load` knows (each can be downloaded).

    ``"m3500_groundtruth"`` (a pose list, see :func:`ground_truth`) is registered as well and
    accepted by :func:`path` and :func:`download`, but is not a graph.
    """
    return list(_GRAPHS)


def info(name: str) -> DataFile:
    """The registry entry of ``name``; a ValueError listing the known names otherwise."""
    try:
        return REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown dataset {name!r}; known names: {', '.join(REGISTRY)}") from None


def user_cache_dir() -> Path:
    """The download cache folder (not created here).

    ``$POSEGRAPH_LESSON_CACHE`` if set; on Windows ``%LOCALAPPDATA%\\posegraph_lesson``;
    elsewhere ``$XDG_CACHE_HOME/posegraph_lesson`` or ``~/.cache/posegraph_lesson``.
    """
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV]).expanduser()
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
    else:
        base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "posegraph_lesson"


def _local_dir() -> Path | None:
    """The folder named by POSEGRAPH_LESSON_DATA, or None when unset; it must exist."""
    value = os.environ.get(DATA_ENV)
    if not value:
        return None
    folder = Path(value).expanduser()
    if not folder.is_dir():
        raise FileNotFoundError(
            f"{DATA_ENV} is set to {value!r}, which is not a folder; "
            f"point it at the folder holding the dataset files, or unset it to download them"
        )
    return folder


def _sha256(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def path(name: str) -> Path:
    """Local path of a registered file, downloading it into the cache if needed.

    Parameters
    ----------
    name : str
        A name from :func:`available`, or ``"m3500_groundtruth"``.

    Returns
    -------
    pathlib.Path
        ``$POSEGRAPH_LESSON_DATA/<file>`` if it exists there, else the verified cached copy.

    Raises
    ------
    ValueError
        Unknown name, or the downloaded bytes do not match the registered sha256.
    FileNotFoundError
        ``POSEGRAPH_LESSON_DATA`` names a folder that does not exist.
    DownloadError
        The file is neither local nor cached and the download failed.
    """
    entry = info(name)
    local = _local_dir()
    if local is not None and (local / entry.filename).is_file():
        return local / entry.filename
    cache = user_cache_dir()
    cached = cache / entry.filename
    if cached.is_file():
        if _sha256(cached) == entry.sha256:
            return cached
        # A truncated or edited copy: fetch it again rather than silently reading wrong data.
        warnings.warn(f"{cached} does not match its sha256; downloading it again", stacklevel=2)
    return download(name, cache_dir=cache)


def download(name: str, *, url: str | None = None, cache_dir: str | os.PathLike[str] | None = None) -> Path:
    """Download a registered file into the cache and verify its sha256.

    The bytes go to a temporary file in the cache folder, which is renamed over the final name
    only once its checksum matches, so a crash or a bad download never leaves a wrong file
    under the real name (and concurrent downloads do not clash).

    Parameters
    ----------
    name : str
        A registered name (see :func:`info`).
    url : str, optional
        Fetch from here instead of the registered URL (tests use a local server).
    cache_dir : str or path-like, optional
        Target folder instead of :func:`user_cache_dir` (created if missing).

    Returns
    -------
    pathlib.Path
        ``cache_dir/<file>``.

    Raises
    ------
    ValueError
        The downloaded bytes do not match the sha256 (nothing is kept).
    DownloadError
        The server could not be reached or answered with an HTTP error.
    """
    entry = info(name)
    url = url or entry.url
    folder = Path(cache_dir) if cache_dir is not None else user_cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    target = folder / entry.filename
    fd, tmp_name = tempfile.mkstemp(dir=folder, prefix=f".{entry.filename}.", suffix=".part")
    tmp = Path(tmp_name)
    hint = f"Without network, set {DATA_ENV} to a folder holding {entry.filename} (from {entry.url})."
    try:
        digest = hashlib.sha256()
        with os.fdopen(fd, "wb") as out:
            try:
                with urllib.request.urlopen(url, timeout=TIMEOUT) as response:
                    for chunk in iter(lambda: response.read(1 << 16), b""):
                        digest.update(chunk)
                        out.write(chunk)
            except urllib.error.HTTPError as exc:
                raise DownloadError(
                    f"downloading dataset {name!r} failed: {url} answered HTTP {exc.code} {exc.reason}. "
                    + hint
                ) from None
            except (urllib.error.URLError, OSError, http.client.HTTPException) as exc:
                reason = getattr(exc, "reason", None) or exc
                raise DownloadError(f"downloading dataset {name!r} failed: {url}: {reason}. {hint}") from None
        actual = digest.hexdigest()
        if actual != entry.sha256:
            raise ValueError(
                f"checksum mismatch for dataset {name!r} from {url}: expected sha256 {entry.sha256}, "
                f"got {actual}; the download was deleted"
            )
        os.replace(tmp, target)  # atomic on one file system
    finally:
        tmp.unlink(missing_ok=True)  # after a successful replace there is nothing left to remove
    return target


def load(name: str) -> PoseGraph:
    """Read a registered pose graph (see :func:`available`); ``graph.name`` is ``name``."""
    if name not in _GRAPHS:
        if name in REGISTRY:
            raise ValueError(f"{name!r} is not a pose graph; use ground_truth() for ground-truth poses")
        info(name)  # raises the unknown-name error
    graph = read_graph(path(name))
    graph.name = name
    return graph


def ground_truth(name: str) -> NDArray[np.float64]:
    """Ground-truth poses of a graph, shape (N, 3), row k for the graph's row k.

    ``"m3500"``: the 3500 poses of ``m3500_groundtruth_poses.dat``; ``"ring"``: the vertices of
    ``ring_groundtruth``.
    """
    if name not in _GROUND_TRUTH:
        known = ", ".join(_GROUND_TRUTH)
        raise ValueError(f"no ground truth for {name!r}; there is ground truth for: {known}")
    kind, source = _GROUND_TRUTH[name]
    if kind == "poses":
        return read_poses(path(source))
    return load(source).poses
