"""`gassidy download` against a local HTTP server (127.0.0.1, through --base-url) serving
small archives built here: success with both archive kinds, resume, wrong sizes, corrupt
and hostile archives, structural failures, unwritable roots, --force, and the --download
flag of `gassidy run` / `gassidy-viewer`. No internet."""
from __future__ import annotations

import functools
import io
import os
import re
import tarfile
import threading
import zipfile
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main as gassidy_main
from gassidy_core.data import download as dl
from gassidy_core.data.download import archive_for, check_sequence, download_sequence, fetch
from gassidy_core.data.registry import SEQUENCES, open_dataset, resolve, sequence_folder
from gassidy_core.errors import DatasetError
from tests.fast_settings import FAST_ARGS

TUM = "rgbd_dataset_freiburg3_walking_static"
BONN = "rgbd_bonn_crowd"
N_FRAMES = 3


# ---------------------------------------------------------------------------------------
# a tiny sequence, packed
# ---------------------------------------------------------------------------------------
def _png(img: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def sequence_files(n: int = N_FRAMES) -> dict[str, bytes]:
    """Relative path -> bytes of an n-frame TUM-layout sequence at the Kinect's 640x480
    (the loaders check the image size against the named camera); a fresh dict each call."""
    return dict(_sequence_files(n))


@functools.lru_cache(maxsize=None)
def _sequence_files(n: int) -> dict[str, bytes]:
    files: dict[str, bytes] = {}
    rgb_lines, depth_lines, gt = ["# rgb"], ["# depth"], ["# groundtruth"]
    for i in range(n):
        t = 100.0 + i / 30
        rgb = np.full((480, 640, 3), 40 + 20 * i, np.uint8)
        rgb[100:200, 100 + 10 * i:300 + 10 * i] = 220
        depth = np.full((480, 640), 10000, np.uint16)
        files[f"rgb/{t:.6f}.png"] = _png(rgb)
        files[f"depth/{t:.6f}.png"] = _png(depth)
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t:.6f} depth/{t:.6f}.png")
        gt.append(f"{t:.6f} {0.01 * i} 0 0 0 0 0 1")
    files["rgb.txt"] = "\n".join(rgb_lines).encode() + b"\n"
    files["depth.txt"] = "\n".join(depth_lines).encode() + b"\n"
    files["groundtruth.txt"] = "\n".join(gt).encode() + b"\n"
    return files


def make_tgz(folder: str, files: dict[str, bytes], extra: dict[str, bytes] | None = None) -> bytes:
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w:gz") as tf:
        for rel, data in {**{f"{folder}/{k}": v for k, v in files.items()}, **(extra or {})}.items():
            info = tarfile.TarInfo(rel)
            info.size = len(data)
            tf.addfile(info, io.BytesIO(data))
    return buf.getvalue()


def make_zip(folder: str, files: dict[str, bytes], extra: dict[str, bytes] | None = None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for rel, data in {**{f"{folder}/{k}": v for k, v in files.items()}, **(extra or {})}.items():
            zf.writestr(rel, data)
    return buf.getvalue()


# ---------------------------------------------------------------------------------------
# the server
# ---------------------------------------------------------------------------------------
class Mirror:
    """What the handler serves and how it misbehaves; ``requests`` logs (file, Range header)."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.requests: list[tuple[str, str | None]] = []
        self.ranges = True              # honour Range (206); False: always 200 with everything
        self.cut_after: int | None = None   # close the connection after this many body bytes, once
        self.claim_length: int | None = None  # a Content-Length other than the truth
        self.url = ""


class _Handler(BaseHTTPRequestHandler):
    def do_GET(self):  # noqa: N802 - http.server's naming
        m: Mirror = self.server.mirror
        name = self.path.rsplit("/", 1)[-1]       # the mirror is flat: /rgbd/<archive file>
        rng = self.headers.get("Range")
        m.requests.append((name, rng))
        data = m.files.get(name)
        if data is None:
            self.send_error(404)
            return
        start = 0
        if rng and m.ranges:
            start = int(re.match(r"bytes=(\d+)-", rng).group(1))
            if start >= len(data):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(data)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(data) - 1}/{len(data)}")
        else:
            self.send_response(200)
        body = data[start:]
        self.send_header("Content-Length", str(m.claim_length or len(body)))
        self.end_headers()
        if m.cut_after is not None:
            body, m.cut_after = body[:m.cut_after], None
            self.close_connection = True
        self.wfile.write(body)

    def log_message(self, *args):
        pass


@pytest.fixture
def mirror():
    server = ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    server.mirror = m = Mirror()
    m.url = f"http://127.0.0.1:{server.server_address[1]}/rgbd"
    m.files[f"{TUM}.tgz"] = make_tgz(TUM, sequence_files())
    m.files[f"{BONN}.zip"] = make_zip(BONN, sequence_files())
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.02}, daemon=True)
    thread.start()
    yield m
    server.shutdown()
    server.server_close()
    thread.join(5)


def _get(m: Mirror, name: str, **kw) -> Path:
    return download_sequence(name, kw.pop("root"), base_url=m.url + "/", progress=False, echo=lambda s: None, **kw)


def leftovers(root: Path) -> list[str]:
    """Everything in the data root that is not a finished sequence folder."""
    return sorted(p.name for p in root.iterdir() if p.name not in (TUM, BONN)) if root.is_dir() else []


# ---------------------------------------------------------------------------------------
# names and URLs
# ---------------------------------------------------------------------------------------
def test_every_registry_name_has_an_official_archive(monkeypatch):
    monkeypatch.delenv(dl.BASE_URL_ENV, raising=False)
    assert archive_for("tum/walk_xyz").url == \
        "https://cvg.cit.tum.de/rgbd/dataset/freiburg3/rgbd_dataset_freiburg3_walking_xyz.tgz"
    assert archive_for("tum/fr1_rpy").url == \
        "https://cvg.cit.tum.de/rgbd/dataset/freiburg1/rgbd_dataset_freiburg1_rpy.tgz"
    assert archive_for("bonn/crowd").url == \
        "https://www.ipb.uni-bonn.de/html/projects/rgbd_dynamic2019/rgbd_bonn_crowd.zip"
    for short, folder in SEQUENCES.items():
        for name in (short, folder, f"{short.split('/')[0]}/{folder}"):
            a = archive_for(name)
            assert a.folder == folder and a.url.endswith(("/" + folder + ".tgz", "/" + folder + ".zip"))
    assert sequence_folder("tum/rgbd_bonn_crowd") is None and sequence_folder("synthetic/walking") is None
    with pytest.raises(DatasetError, match="not a TUM RGB-D or BONN sequence name"):
        archive_for("tum/walking_nowhere")
    monkeypatch.setenv(dl.BASE_URL_ENV, "http://mirror.example/x/")
    assert archive_for("bonn/crowd").url == "http://mirror.example/x/rgbd_bonn_crowd.zip"
    assert archive_for("bonn/crowd", "https://other.example").url == "https://other.example/rgbd_bonn_crowd.zip"
    for short in ("tum/fr1_360", "tum/fr1_floor", "tum/fr1_desk2", "tum/fr1_plant", "tum/fr1_teddy",
                  "tum/fr2_desk_with_person", "tum/fr2_pioneer_slam", "tum/fr3_long_office_household",
                  "tum/fr3_nostructure_texture_far", "tum/fr3_structure_texture_near", "tum/fr3_sitting_xyz"):
        assert short in SEQUENCES


# ---------------------------------------------------------------------------------------
# success, already there, --force
# ---------------------------------------------------------------------------------------
def test_tgz_and_zip_unpack_into_place_and_open(mirror, tmp_path):
    root = tmp_path / "data"
    assert _get(mirror, "tum/walk_static", root=root) == root / TUM
    assert _get(mirror, BONN, root=root) == root / BONN          # official folder name as the name
    assert leftovers(root) == []                                  # no archive, .part or temp folder
    tum = open_dataset("tum/walk_static", root)
    bonn = open_dataset("bonn/crowd", root)
    assert len(tum) == len(bonn) == N_FRAMES
    assert tum[0].rgb.shape == (480, 640, 3) and bonn[2].depth_m.max() == pytest.approx(2.0)
    assert [r[1] for r in mirror.requests] == [None, None]


def test_already_there_is_kept_and_force_replaces(mirror, tmp_path):
    root = tmp_path / "data"
    _get(mirror, "tum/walk_static", root=root)
    (root / TUM / "mine.txt").write_text("x")
    notes: list[str] = []
    assert download_sequence("tum/walk_static", root, base_url=mirror.url, echo=notes.append) == root / TUM
    assert "already there" in notes[0] and len(mirror.requests) == 1 and (root / TUM / "mine.txt").exists()
    _get(mirror, "tum/walk_static", root=root, force=True)
    assert len(mirror.requests) == 2 and not (root / TUM / "mine.txt").exists()
    assert check_sequence(root / TUM) == N_FRAMES and leftovers(root) == []


def test_broken_existing_folder_needs_force(mirror, tmp_path):
    root = tmp_path / "data"
    _get(mirror, "bonn/crowd", root=root)
    (root / BONN / "depth.txt").unlink()
    with pytest.raises(DatasetError, match=r"exists but is not a complete sequence.*depth\.txt.*--force"):
        _get(mirror, "bonn/crowd", root=root)
    _get(mirror, "bonn/crowd", root=root, force=True)
    assert check_sequence(root / BONN) == N_FRAMES


def test_sequence_sorted_under_tum_counts_as_there(mirror, tmp_path):
    root = tmp_path / "data"
    _get(mirror, "tum/walk_static", root=root)
    (root / "tum").mkdir()
    os.rename(root / TUM, root / "tum" / TUM)
    assert _get(mirror, "tum/walk_static", root=root) == root / "tum" / TUM
    assert len(mirror.requests) == 1


# ---------------------------------------------------------------------------------------
# transfer problems
# ---------------------------------------------------------------------------------------
def test_interrupted_transfer_keeps_the_part_and_resumes(mirror, tmp_path):
    root = tmp_path / "data"
    data = mirror.files[f"{TUM}.tgz"]
    mirror.cut_after = len(data) // 2
    with pytest.raises(DatasetError) as e:
        _get(mirror, "tum/walk_static", root=root)
    msg = str(e.value)
    part = root / ".downloads" / f"{TUM}.tgz.part"
    assert "broke off" in msg and f"{len(data) // 2} of {len(data)} bytes" in msg and str(part) in msg
    assert "run the same command again to resume" in msg
    assert part.read_bytes() == data[:len(data) // 2] and not (root / TUM).exists()
    assert _get(mirror, "tum/walk_static", root=root) == root / TUM
    assert mirror.requests[-1] == (f"{TUM}.tgz", f"bytes={len(data) // 2}-")
    assert check_sequence(root / TUM) == N_FRAMES and leftovers(root) == []


def test_resumed_file_is_byte_identical(mirror, tmp_path):
    data = mirror.files[f"{BONN}.zip"]
    dest = tmp_path / "dl" / f"{BONN}.zip"
    url = f"{mirror.url}/{BONN}.zip"
    mirror.cut_after = 1000
    with pytest.raises(DatasetError, match="broke off after 1000 of"):
        fetch(url, dest, progress=False, echo=lambda s: None)
    mirror.cut_after = 500                                   # breaks again, after 1500 bytes in all
    with pytest.raises(DatasetError, match="broke off after 1500 of"):
        fetch(url, dest, progress=False, echo=lambda s: None)
    assert fetch(url, dest, progress=False, echo=lambda s: None) == dest
    assert dest.read_bytes() == data and not dest.with_name(dest.name + ".part").exists()
    assert [r for _, r in mirror.requests] == [None, "bytes=1000-", "bytes=1500-"]


def test_server_without_range_support_starts_over(mirror, tmp_path):
    data = mirror.files[f"{BONN}.zip"]
    dest = tmp_path / f"{BONN}.zip"
    dest.with_name(dest.name + ".part").write_bytes(b"garbage that must not stay in front")
    mirror.ranges = False
    notes: list[str] = []
    fetch(f"{mirror.url}/{BONN}.zip", dest, progress=False, echo=notes.append)
    assert dest.read_bytes() == data and any("starting over" in n for n in notes)


def test_part_already_complete_is_finished_on_416(mirror, tmp_path):
    data = mirror.files[f"{BONN}.zip"]
    dest = tmp_path / f"{BONN}.zip"
    dest.with_name(dest.name + ".part").write_bytes(data)
    fetch(f"{mirror.url}/{BONN}.zip", dest, progress=False, echo=lambda s: None)
    assert dest.read_bytes() == data and mirror.requests == [(f"{BONN}.zip", f"bytes={len(data)}-")]


def test_oversized_part_is_restarted_on_416(mirror, tmp_path):
    data = mirror.files[f"{BONN}.zip"]
    dest = tmp_path / f"{BONN}.zip"
    dest.with_name(dest.name + ".part").write_bytes(data + b"extra")
    fetch(f"{mirror.url}/{BONN}.zip", dest, progress=False, echo=lambda s: None)
    assert dest.read_bytes() == data and [r for _, r in mirror.requests] == [f"bytes={len(data) + 5}-", None]


def test_size_other_than_the_known_one_is_refused(mirror, tmp_path, monkeypatch):
    root = tmp_path / "data"
    real = len(mirror.files[f"{BONN}.zip"])
    monkeypatch.setitem(dl.KNOWN_ARCHIVES, f"{BONN}.zip", (real + 1, None))
    with pytest.raises(DatasetError, match=rf"offers {real} bytes but {BONN}\.zip is known to be {real + 1}"):
        _get(mirror, "bonn/crowd", root=root)
    assert leftovers(root) == []                                  # no .part, no empty .downloads/


def test_known_size_and_md5_are_verified(mirror, tmp_path, monkeypatch):
    import hashlib

    data = mirror.files[f"{BONN}.zip"]
    root = tmp_path / "data"
    monkeypatch.setitem(dl.KNOWN_ARCHIVES, f"{BONN}.zip", (len(data), "0" * 32))
    with pytest.raises(DatasetError, match="md5 .* differs from the published 0{32}; the file was deleted"):
        _get(mirror, "bonn/crowd", root=root)
    assert leftovers(root) == []
    monkeypatch.setitem(dl.KNOWN_ARCHIVES, f"{BONN}.zip", (len(data), hashlib.md5(data).hexdigest()))
    assert _get(mirror, "bonn/crowd", root=root) == root / BONN


def test_content_length_larger_than_the_body_is_a_broken_transfer(mirror, tmp_path):
    root = tmp_path / "data"
    data = mirror.files[f"{TUM}.tgz"]
    mirror.claim_length = len(data) + 100
    with pytest.raises(DatasetError, match=rf"broke off after {len(data)} of {len(data) + 100} bytes"):
        _get(mirror, "tum/walk_static", root=root)
    assert not (root / TUM).exists()


def test_content_length_smaller_than_the_archive_gives_a_corrupt_archive(mirror, tmp_path):
    root = tmp_path / "data"
    mirror.claim_length = len(mirror.files[f"{TUM}.tgz"]) // 2     # the client stops there: a truncated gzip
    with pytest.raises(DatasetError, match=rf"{TUM}\.tgz is not a valid archive .*it was deleted"):
        _get(mirror, "tum/walk_static", root=root)
    assert leftovers(root) == []


def test_http_error_and_unreachable_host(mirror, tmp_path):
    with pytest.raises(DatasetError, match=r"rgbd_bonn_balloon\.zip failed: HTTP 404"):
        _get(mirror, "bonn/balloon", root=tmp_path)
    with pytest.raises(DatasetError, match=r"cannot reach http://127\.0\.0\.1:9/rgbd_bonn_balloon\.zip"):
        download_sequence("bonn/balloon", tmp_path, base_url="http://127.0.0.1:9", progress=False,
                          echo=lambda s: None)


# ---------------------------------------------------------------------------------------
# bad archives
# ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["tgz", "zip"])
def test_corrupt_archive_is_deleted_and_nothing_unpacked(mirror, tmp_path, kind):
    name, folder = ("tum/walk_static", TUM) if kind == "tgz" else ("bonn/crowd", BONN)
    good = mirror.files[f"{folder}.{kind}"]
    mirror.files[f"{folder}.{kind}"] = good[:len(good) // 2] + bytes(len(good) - len(good) // 2)
    root = tmp_path / "data"
    with pytest.raises(DatasetError, match=rf"{folder}\.{kind} is not a valid archive .*it was deleted"):
        _get(mirror, name, root=root)
    assert leftovers(root) == []


@pytest.mark.parametrize("kind", ["tgz", "zip"])
def test_member_outside_the_folder_is_refused(mirror, tmp_path, kind):
    name, folder = ("tum/walk_static", TUM) if kind == "tgz" else ("bonn/crowd", BONN)
    make = make_tgz if kind == "tgz" else make_zip
    mirror.files[f"{folder}.{kind}"] = make(folder, sequence_files(), {"../evil.txt": b"owned"})
    root = tmp_path / "data"
    with pytest.raises(DatasetError, match="not a valid archive"):
        _get(mirror, name, root=root)
    assert not (tmp_path / "evil.txt").exists() and leftovers(root) == []


def _broken(drop: str | None = None, truncate: str | None = None) -> dict[str, bytes]:
    files = sequence_files()
    if drop:
        del files[drop]
    if truncate:
        key = next(k for k in files if k.startswith(truncate))
        files[key] = files[key][:-20]
    return files


@pytest.mark.parametrize("files, match", [
    (_broken(drop="depth.txt"), r"depth\.txt missing"),
    (_broken(drop=next(k for k in sequence_files() if k.startswith("rgb/"))),
     r"3 rgb images listed but 1 of them missing \(2 PNG files in rgb/"),
    (_broken(truncate="depth/"), r"truncated PNG"),
], ids=["no-depth-index", "count-mismatch", "truncated-png"])
def test_structural_check_failure_leaves_nothing(mirror, tmp_path, files, match):
    mirror.files[f"{BONN}.zip"] = make_zip(BONN, files)
    root = tmp_path / "data"
    with pytest.raises(DatasetError, match=match) as e:
        _get(mirror, "bonn/crowd", root=root)
    assert f"{BONN}.zip:{BONN}" in str(e.value) and "nothing was unpacked" in str(e.value)
    assert leftovers(root) == [] and not (root / BONN).exists()


def test_not_a_png_is_caught(tmp_path):
    files = sequence_files(1)
    key = next(k for k in files if k.startswith("rgb/"))
    files[key] = b"JFIF" + files[key]
    for rel, data in files.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_bytes(data)
    with pytest.raises(DatasetError, match="is not a PNG file"):
        check_sequence(tmp_path)


# ---------------------------------------------------------------------------------------
# the disk
# ---------------------------------------------------------------------------------------
def test_data_root_that_cannot_be_a_folder_fails_before_any_download(mirror, tmp_path):
    (tmp_path / "file").write_text("not a folder")
    root = tmp_path / "file" / "data"
    with pytest.raises(DatasetError, match=rf"cannot write into the data root folder {re.escape(str(root))}"):
        _get(mirror, "bonn/crowd", root=root)
    assert mirror.requests == []


@pytest.mark.skipif(os.geteuid() == 0, reason="runs as root, which writes into a chmod 0o500 folder anyway "
                    "(the data-root-is-a-file test covers the same check)")
def test_read_only_data_root_fails_before_any_download(mirror, tmp_path):
    root = tmp_path / "data"
    root.mkdir()
    root.chmod(0o500)
    try:
        with pytest.raises(DatasetError, match=rf"cannot write into the data root folder {re.escape(str(root))}"):
            _get(mirror, "bonn/crowd", root=root)
    finally:
        root.chmod(0o700)
    assert mirror.requests == [] and leftovers(root) == []


# ---------------------------------------------------------------------------------------
# the command line
# ---------------------------------------------------------------------------------------
def test_cli_download_prints_where_it_went(mirror, tmp_path, capsys):
    root = tmp_path / "data"
    assert gassidy_main(["download", "bonn/crowd", "--base-url", mirror.url, "--data-root", str(root), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert f"bonn/crowd: {root / BONN}" in out and check_sequence(root / BONN) == N_FRAMES
    assert gassidy_main(["download", "tum/walk_static", "tum/nowhere", "--base-url", mirror.url,
                         "--data-root", str(root)]) == 2
    assert "'tum/nowhere' is not a TUM RGB-D or BONN sequence name" in capsys.readouterr().err
    assert not (root / TUM).exists()                        # names are checked before any download
    assert gassidy_main(["download", "--list"]) == 0
    assert "rgbd_dataset_freiburg1_rpy.tgz" in capsys.readouterr().out


def test_cli_download_uses_the_mirror_variable(mirror, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(dl.BASE_URL_ENV, mirror.url)
    monkeypatch.setenv("GASSIDY_DATA", str(tmp_path / "env_root"))
    assert gassidy_main(["download", "tum/rgbd_dataset_freiburg3_walking_static", "--quiet"]) == 0
    assert (tmp_path / "env_root" / TUM).is_dir() and str(tmp_path / "env_root" / TUM) in capsys.readouterr().out


def test_missing_sequence_message_gives_the_download_command(tmp_path, capsys):
    empty = tmp_path / "empty dir"
    empty.mkdir()
    assert gassidy_main(["run", "--dataset", "tum/walk_static", "--data-root", str(empty),
                         "--out", str(tmp_path / "out")]) == 2
    assert f"run: gassidy download tum/walk_static --data-root '{empty}'" in capsys.readouterr().err
    with pytest.raises(DatasetError, match=f"gassidy download {BONN} --data-root"):
        resolve(BONN, empty)


def test_run_download_fetches_then_runs(mirror, tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(dl.BASE_URL_ENV, mirror.url)
    root, out = tmp_path / "data", tmp_path / "out"
    rc = gassidy_main(["run", "--dataset", "tum/walk_static", "--data-root", str(root), "--download",
                       "--frames", "2", "--quiet", "--out", str(out), *FAST_ARGS])
    assert rc == 0, capsys.readouterr().err
    assert check_sequence(root / TUM) == N_FRAMES
    assert len((out / "trajectory.txt").read_text().split("\n")) >= 2 and "done: 2 frames" in capsys.readouterr().out


def test_viewer_download_fetches_before_the_session_opens(mirror, tmp_path, monkeypatch):
    import app.viewer.live
    import app.viewer.session
    from app.viewer.cli import build_parser, build_viewer, viewer_config

    monkeypatch.setenv(dl.BASE_URL_ENV, mirror.url)
    seen = []
    monkeypatch.setattr(app.viewer.session, "SlamSession", lambda cfg, open_source, *a, **k: open_source)
    monkeypatch.setattr(app.viewer.live, "LiveViewer", lambda session, *a, **k: seen.append(session))
    root = tmp_path / "data"
    args = build_parser().parse_args(["--dataset", "bonn/crowd", "--data-root", str(root), "--download", *FAST_ARGS])
    build_viewer(args)
    assert check_sequence(root / BONN) == N_FRAMES
    dataset, _ = seen[0](viewer_config(args)[0])     # the session's opener finds the downloaded folder
    assert dataset.name == BONN and len(dataset) == N_FRAMES
