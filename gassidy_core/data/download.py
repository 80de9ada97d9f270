"""Fetch a TUM RGB-D or BONN RGB-D Dynamic sequence archive from its official host (or a
mirror), resumably, check it, and unpack it into the data root atomically.

Files under the data root while it works:

    .downloads/<archive>.part   the transfer in progress (kept when it breaks: the same
                                command resumes it with an HTTP Range request)
    .downloads/<archive>        the complete archive, once its size is confirmed (deleted
                                after unpacking)
    .unpack-<folder>-XXXX/      the archive unpacked and checked, then renamed to
    <folder>/                   the sequence: complete, or not there at all

Neither host publishes checksums, so a download is trusted when its byte count matches
Content-Length / Content-Range (and the size / md5 in :data:`KNOWN_ARCHIVES`, where one is
recorded) and the unpacked folder passes :func:`check_sequence`.
"""
from __future__ import annotations

import gzip
import hashlib
import http.client
import lzma
import os
import re
import shutil
import sys
import tarfile
import tempfile
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Callable
from urllib.error import HTTPError, URLError
from urllib.request import Request, urlopen

from gassidy_core.data.registry import (  # download_command: made there, still importable from here
    SEQUENCES,
    default_data_root,
    download_command,
    resolve,
    sequence_folder,
    short_name,
)
from gassidy_core.data.tum import read_associations, read_file_list, read_groundtruth
from gassidy_core.errors import DatasetError

TUM_ARCHIVE_BASE = "https://cvg.cit.tum.de/rgbd/dataset"                       # + /freiburgN/<folder>.tgz
BONN_ARCHIVE_BASE = "https://www.ipb.uni-bonn.de/html/projects/rgbd_dynamic2019"  # + /<folder>.zip
BASE_URL_ENV = "GASSIDY_DOWNLOAD_BASE"   # a mirror keeping the official file names, flat: BASE/<file>
DOWNLOADS_DIR = ".downloads"
UNPACK_PREFIX = ".unpack-"

#: archive file name -> (size in bytes or None, md5 hex or None). Empty: the hosts publish
#: neither; a value recorded here is verified.
KNOWN_ARCHIVES: dict[str, tuple[int | None, str | None]] = {}

TIMEOUT_S = 60.0
CHUNK = 1 << 20
PNG_START = b"\x89PNG\r\n\x1a\n"
PNG_END = b"IEND\xaeB`\x82"           # the IEND chunk and its CRC: a truncated PNG lacks it

Echo = Callable[[str], None]


def _note(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


@dataclass(frozen=True)
class Archive:
    """Where one sequence's archive comes from and what it must unpack to."""

    name: str                 # as asked (short or official name)
    folder: str               # official folder name, e.g. rgbd_bonn_crowd
    url: str
    size: int | None = None   # bytes, when known
    md5: str | None = None

    @property
    def file_name(self) -> str:
        return self.url.rsplit("/", 1)[-1]

    @property
    def dataset(self) -> str:
        return "bonn" if self.folder.startswith("rgbd_bonn_") else "tum"


def official_url(folder: str) -> str:
    """The official archive of an official folder name (TUM: .tgz per freiburgN, BONN: .zip)."""
    if folder.startswith("rgbd_bonn_"):
        return f"{BONN_ARCHIVE_BASE}/{folder}.zip"
    m = re.search(r"freiburg(\d)", folder)
    if m is None:
        raise DatasetError(f"{folder}: not a TUM RGB-D folder name (no freiburg1/2/3 in it)")
    return f"{TUM_ARCHIVE_BASE}/freiburg{m.group(1)}/{folder}.tgz"


def archive_for(name: str, base_url: str | None = None) -> Archive:
    """The archive of a TUM / BONN sequence (short name, official folder name or
    ``tum/<folder>``). ``base_url`` (else $GASSIDY_DOWNLOAD_BASE) replaces the official host:
    ``<base_url>/<archive file name>``."""
    folder = sequence_folder(name)
    if folder is None:
        raise DatasetError(f"{name!r} is not a TUM RGB-D or BONN sequence name (e.g. tum/walk_xyz, bonn/crowd, "
                           "rgbd_bonn_crowd); `gassidy download --list` shows them all")
    url = official_url(folder)
    base = base_url if base_url is not None else os.environ.get(BASE_URL_ENV)
    if base:
        url = f"{base.rstrip('/')}/{url.rsplit('/', 1)[-1]}"
    size, md5 = KNOWN_ARCHIVES.get(url.rsplit("/", 1)[-1], (None, None))
    return Archive(str(name), folder, url, size, md5)


def all_archives() -> list[Archive]:
    """One entry per official folder, named by its preferred short name (for --list)."""
    return [archive_for(short_name(f) or f) for f in sorted(set(SEQUENCES.values()))]


# ---------------------------------------------------------------------------------------
# the whole job
# ---------------------------------------------------------------------------------------
def download_sequence(name: str, data_root: str | Path | None = None, *, base_url: str | None = None,
                      force: bool = False, progress: bool = True, echo: Echo = _note) -> Path:
    """Make ``<data root>/<official folder>`` hold the named sequence; returns its folder.

    A folder already there (flat or under ``tum/`` / ``bonn/``) that passes
    :func:`check_sequence` is kept ("already there"); one that fails is an error unless
    ``force``, which downloads again and replaces it (as it does for a good one). Every
    failure is a DatasetError that says what is left on disk: a broken transfer keeps its
    ``.part`` file for the next try, a bad archive is deleted, a temp folder never stays.
    """
    archive = archive_for(name, base_url)
    root = default_data_root(data_root)
    present = [p for p in (root / archive.folder, root / archive.dataset / archive.folder) if p.is_dir()]
    target = present[0] if present else root / archive.folder
    if present and not force:
        try:
            n = check_sequence(target)
        except DatasetError as exc:
            raise DatasetError(f"{target} exists but is not a complete sequence ({exc}); "
                               f"pass --force to download it again and replace it") from None
        echo(f"{name}: already there: {target} ({n} frames)")
        return target
    _check_writable(root)
    _check_writable(target.parent)
    try:
        path = fetch(archive.url, root / DOWNLOADS_DIR / archive.file_name, size=archive.size, md5=archive.md5,
                     progress=progress, echo=echo)
        n = unpack(path, archive.folder, target, replace=force)
    finally:
        _remove_if_empty(root / DOWNLOADS_DIR)      # unless a .part (or a kept archive) is in it
    echo(f"{name}: {n} frames unpacked and checked: {target}")
    return target


def ensure_sequence(name: str, data_root: str | Path | None = None, **options) -> Path:
    """The sequence's folder as :func:`~gassidy_core.data.registry.resolve` finds it, taken
    as it is; downloaded first (:func:`download_sequence` ``options``) when absent. This is
    ``--download`` of ``gassidy run`` / ``gassidy-viewer``: a folder the user already has
    (perhaps trimmed on purpose) is never second-guessed."""
    try:
        return resolve(name, data_root)
    except DatasetError:
        return download_sequence(name, data_root, **options)


def _check_writable(folder: Path) -> None:
    """Create ``folder`` and a file in it now, so a read-only disk fails before any download."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".write-test-", dir=folder)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise DatasetError(f"cannot write into the data root folder {folder} ({exc.strerror or exc}); "
                           "choose a writable one with --data-root or $GASSIDY_DATA") from None


def _remove_if_empty(folder: Path) -> None:
    try:
        folder.rmdir()
    except OSError:
        pass


# ---------------------------------------------------------------------------------------
# transfer
# ---------------------------------------------------------------------------------------
def _mb(n: int) -> str:
    return f"{n / 1e6:.1f} MB"


def _content_range(value: str | None) -> tuple[int | None, int | None]:
    """(first byte, total) of ``bytes START-END/TOTAL`` or ``bytes */TOTAL`` (None if absent)."""
    m = re.match(r"\s*bytes\s+(?:(\d+)-\d+|\*)/(\d+|\*)", value or "")
    if not m:
        return None, None
    return (int(m.group(1)) if m.group(1) else None), (int(m.group(2)) if m.group(2) != "*" else None)


def fetch(url: str, dest: Path, *, size: int | None = None, md5: str | None = None, progress: bool = True,
          echo: Echo = _note) -> Path:
    """Download ``url`` to ``dest`` through ``dest.part``, resuming a part file left by an
    earlier try (``Range: bytes=N-``: 206 appends, 200 starts over, 416 with the part
    already whole finishes it). The byte count must match Content-Length / Content-Range
    and ``size``; ``md5`` is checked when given. A ``dest`` already there is taken as done."""
    if dest.is_file() and (size is None or dest.stat().st_size == size):
        _check_md5(dest, md5, url)
        return dest
    part = dest.with_name(dest.name + ".part")
    dest.parent.mkdir(parents=True, exist_ok=True)
    have = part.stat().st_size if part.is_file() else 0
    headers = {"User-Agent": "gassidy-download"}
    if have:
        headers["Range"] = f"bytes={have}-"
    try:
        resp = urlopen(Request(url, headers=headers), timeout=TIMEOUT_S)
    except HTTPError as exc:
        if exc.code == 416 and have:
            total = _content_range(exc.headers.get("Content-Range"))[1]
            if total == have and (size is None or size == have):     # the last try got every byte
                return _finish(part, dest, have, md5, url, echo)
            part.unlink()
            echo(f"{url}: the server refuses to resume at byte {have}; starting over")
            return fetch(url, dest, size=size, md5=md5, progress=progress, echo=echo)
        raise DatasetError(f"download of {url} failed: HTTP {exc.code} {exc.reason}") from None
    except (URLError, OSError, http.client.HTTPException) as exc:
        reason = getattr(exc, "reason", None) or exc
        raise DatasetError(f"cannot reach {url} ({reason}); check the network or point --base-url "
                           f"(or ${BASE_URL_ENV}) at a mirror") from None
    with resp:
        length = resp.headers.get("Content-Length")
        length = int(length) if length and length.isdigit() else None
        if resp.status == 206:
            start, total = _content_range(resp.headers.get("Content-Range"))
            if start != have:
                part.unlink()
                raise DatasetError(f"{url}: asked to resume at byte {have}, the server sent a range from "
                                   f"byte {start}; the partial file was deleted: run the command again")
            if total is None and length is not None:
                total = have + length
            mode = "ab"
            echo(f"resuming {dest.name} at {_mb(have)}")
        else:
            if have:
                echo(f"{url}: the server does not resume; starting over")
            have, total, mode = 0, length, "wb"
        if size is not None and total is not None and total != size:
            part.unlink(missing_ok=True)
            raise DatasetError(f"{url}: the server offers {total} bytes but {dest.name} is known to be {size} "
                               "bytes (wrong file or a stale mirror); nothing was kept")
        total = total if total is not None else size
        got, broke = _copy(resp, part, mode, have, total, dest.name, progress)
    if total is not None and got > total:
        part.unlink()
        raise DatasetError(f"{url}: received {got} bytes, more than the {total} announced; "
                           "the download was deleted")
    if broke or (total is not None and got < total):
        of = f" of {total}" if total is not None else ""
        raise DatasetError(f"transfer of {url} broke off after {got}{of} bytes ({broke or 'connection closed early'}); "
                           f"the partial file {part} is kept: run the same command again to resume")
    return _finish(part, dest, got, md5, url, echo)


def _copy(resp, part: Path, mode: str, have: int, total: int | None, label: str,
          progress: bool) -> tuple[int, str | None]:
    """Stream the response body into ``part``: (bytes now in it, why the network broke or None)."""
    from tqdm import tqdm

    got, broke = have, None
    try:
        out = open(part, mode)
    except OSError as exc:
        raise DatasetError(f"cannot write {part} ({exc.strerror or exc})") from None
    with out, tqdm(total=total, initial=have, unit="B", unit_scale=True, unit_divisor=1024, desc=label,
                   file=sys.stderr, disable=None if progress else True, leave=False) as bar:
        while True:
            try:
                chunk = resp.read(CHUNK)
            except (OSError, http.client.HTTPException) as exc:
                broke = str(exc) or type(exc).__name__
                break
            if not chunk:
                break
            try:
                out.write(chunk)
            except OSError as exc:
                raise DatasetError(f"cannot write {part} ({exc.strerror or exc}); the {_mb(got)} written so far "
                                   "are kept: free some space and run the same command again") from None
            got += len(chunk)
            bar.update(len(chunk))
    return got, broke


def _finish(part: Path, dest: Path, got: int, md5: str | None, url: str, echo: Echo) -> Path:
    _check_md5(part, md5, url)
    part.replace(dest)
    echo(f"downloaded {dest.name} ({_mb(got)}) from {url}")
    return dest


def _check_md5(path: Path, md5: str | None, url: str) -> None:
    if not md5:
        return
    h = hashlib.md5(usedforsecurity=False)
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(CHUNK), b""):
            h.update(block)
    if h.hexdigest() != md5.lower():
        path.unlink()
        raise DatasetError(f"{url}: md5 {h.hexdigest()} differs from the published {md5}; the file was deleted")


# ---------------------------------------------------------------------------------------
# unpacking
# ---------------------------------------------------------------------------------------
class _UnsafeArchive(Exception):
    """A member that would land outside the extraction folder."""


# What a damaged or hostile archive raises while being read (gzip's error is an OSError,
# so it is listed before the OSError of a full or read-only disk is caught).
_CORRUPT = (tarfile.TarError, zipfile.BadZipFile, EOFError, zlib.error, gzip.BadGzipFile, lzma.LZMAError,
            _UnsafeArchive)


def _check_member(name: str) -> None:
    p = PurePosixPath(name.replace("\\", "/"))
    if p.is_absolute() or ".." in p.parts or (p.parts and ":" in p.parts[0]):
        raise _UnsafeArchive(f"member {name!r} points outside the archive's folder")


def _extract(archive: Path, into: Path) -> None:
    if archive.suffix.lower() == ".zip":
        with zipfile.ZipFile(archive) as zf:
            for info in zf.infolist():
                _check_member(info.filename)
            zf.extractall(into)                 # reads every member: CRCs are checked
        return
    with tarfile.open(archive, "r:*") as tf:
        if hasattr(tarfile, "data_filter"):     # Python >= 3.11.4 / 3.12: blocks traversal and links out
            tf.extractall(into, filter="data")
        else:                                   # pragma: no cover - older Pythons
            members = tf.getmembers()
            for m in members:
                _check_member(m.name)
                if m.issym() or m.islnk() or m.isdev():
                    raise _UnsafeArchive(f"member {m.name!r} is a link or device")
            tf.extractall(into, members)
        # tarfile takes a damaged header after the first as the end of the archive; reading
        # the compressed stream to its end makes gzip / bz2 / xz check their CRC and length.
        while tf.fileobj.read(CHUNK):
            pass


def _sequence_in(tmp: Path, folder: str, archive: Path) -> Path:
    """The unpacked sequence: ``<folder>/``, else the archive's one top-level folder, else
    the top level itself when the index files lie there (a flat mirror archive)."""
    if (tmp / folder).is_dir():
        return tmp / folder
    top = [p for p in tmp.iterdir() if not p.name.startswith((".", "__MACOSX"))]
    if len(top) == 1 and top[0].is_dir():
        return top[0]
    if any((tmp / n).is_file() for n in ("rgb.txt", "associations.txt")):
        return tmp
    names = ", ".join(sorted(p.name for p in top)[:5]) or "nothing"
    raise DatasetError(f"{archive.name} holds no {folder}/ folder (top level: {names})")


def unpack(archive: Path, folder: str, target: Path, *, replace: bool = False) -> int:
    """Unpack ``archive`` into a hidden temp folder beside ``target``, check it
    (:func:`check_sequence`) and rename it to ``target``; returns the frame count. A bad
    archive is deleted, the temp folder always removed, so ``target`` is whole or absent."""
    if target.exists() and not replace:
        raise DatasetError(f"{target} already exists; pass --force to replace it")
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f"{UNPACK_PREFIX}{folder}-", dir=target.parent))
    except OSError as exc:
        raise DatasetError(f"cannot create a folder in {target.parent} ({exc.strerror or exc})") from None
    try:
        try:
            _extract(archive, tmp)
        except _CORRUPT as exc:
            archive.unlink(missing_ok=True)
            raise DatasetError(f"{archive.name} is not a valid archive ({exc or type(exc).__name__}); it was deleted "
                               "and nothing was unpacked: run the same command again to download it anew") from None
        except OSError as exc:
            raise DatasetError(f"cannot unpack {archive} into {target.parent} ({exc.strerror or exc}); nothing was "
                               "unpacked, the archive is kept: fix that and run the same command again") from None
        seq = _sequence_in(tmp, folder, archive)
        try:
            n = check_sequence(seq)
        except DatasetError as exc:
            archive.unlink(missing_ok=True)
            where = str(exc).replace(str(seq), f"{archive.name}:{folder}")
            raise DatasetError(f"the archive does not hold a usable sequence: {where}; the download was deleted "
                               "and nothing was unpacked") from None
        _move_into_place(seq, target, replace)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    archive.unlink(missing_ok=True)
    return n


def _move_into_place(seq: Path, target: Path, replace: bool) -> None:
    """``os.rename`` (same filesystem: atomic); an existing ``target`` (``replace`` only) is
    moved aside first and put back if the rename fails."""
    old = None
    try:
        if target.exists():
            if not replace:
                raise DatasetError(f"{target} appeared while unpacking; pass --force to replace it")
            old = Path(tempfile.mkdtemp(prefix=f".old-{target.name}-", dir=target.parent))
            os.rename(target, old / target.name)
        try:
            os.rename(seq, target)
        except OSError:
            if old is not None:
                os.rename(old / target.name, target)
            raise
    except OSError as exc:
        raise DatasetError(f"cannot move the unpacked sequence to {target} ({exc.strerror or exc})") from None
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


# ---------------------------------------------------------------------------------------
# structural check
# ---------------------------------------------------------------------------------------
def _png_problem(path: Path) -> str | None:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            f.seek(max(0, path.stat().st_size - len(PNG_END)))
            tail = f.read()
    except OSError as exc:
        return f"cannot be read ({exc.strerror or exc})"
    if head != PNG_START:
        return "is not a PNG file"
    if not tail.endswith(PNG_END):
        return "is a truncated PNG (no IEND chunk at the end)"
    return None


def check_sequence(folder: Path) -> int:
    """Number of rgb images of a TUM-layout sequence folder; DatasetError naming the first
    problem. Checked: rgb.txt + depth.txt (or associations.txt) parse; every listed image
    exists, so the listed counts match the files in rgb/ and depth/; every one starts with
    the PNG signature and ends with the IEND chunk (cheap: two small reads per file, and it
    catches the truncation a tar archive cannot); groundtruth.txt parses where present."""
    folder = Path(folder)
    rgb_txt, depth_txt, assoc_txt = (folder / n for n in ("rgb.txt", "depth.txt", "associations.txt"))
    if rgb_txt.is_file() and depth_txt.is_file():
        lists = {"rgb": [f for _, f in read_file_list(rgb_txt)], "depth": [f for _, f in read_file_list(depth_txt)]}
    elif assoc_txt.is_file():
        rows = read_associations(assoc_txt)
        lists = {"rgb": [r[1] for r in rows], "depth": [r[3] for r in rows]}
    else:
        lacking = [n for n in ("rgb.txt", "depth.txt") if not (folder / n).is_file()]
        raise DatasetError(f"{folder}: {' and '.join(lacking)} missing (and no associations.txt)")
    for kind, files in lists.items():
        missing = [f for f in files if not (folder / f).is_file()]
        if missing:
            present = sum(1 for _ in (folder / kind).glob("*.png")) if (folder / kind).is_dir() else 0
            raise DatasetError(f"{folder}: {len(files)} {kind} images listed but {len(missing)} of them missing "
                               f"({present} PNG files in {kind}/; first missing: {missing[0]})")
        for f in files:
            problem = _png_problem(folder / f)
            if problem:
                raise DatasetError(f"{folder / f} {problem}")
    if (folder / "groundtruth.txt").is_file():
        read_groundtruth(folder / "groundtruth.txt")
    return len(lists["rgb"])
