"""Download machinery on local files and a local HTTP server (127.0.0.1), and safe extraction."""

from __future__ import annotations

import hashlib
import http.server
import io as pyio
import stat
import tarfile
import threading
import urllib.error
import zipfile
from pathlib import Path

import numpy as np
import pytest

from selfdeco_lite import io
from selfdeco_lite.datasets import download as dl

PAYLOAD = bytes(range(256)) * 400  # 102400 bytes


# ----------------------------------------------------------------------------- a bounded local server


class _Handler(http.server.BaseHTTPRequestHandler):
    """Serves PAYLOAD at /data.bin with Range support; ``server.drop_first`` cuts the first reply short."""

    def log_message(self, *args):  # quiet
        pass

    def do_GET(self):
        srv = self.server
        srv.requests.append(self.headers.get("Range"))
        if self.path != "/data.bin":
            self.send_error(404)
            return
        start = 0
        rng = self.headers.get("Range")
        if rng and srv.ranges:
            start = int(rng.split("=")[1].split("-")[0])
            if start >= len(PAYLOAD):
                self.send_response(416)
                self.send_header("Content-Range", f"bytes */{len(PAYLOAD)}")
                self.send_header("Content-Length", "0")
                self.end_headers()
                return
            self.send_response(206)
            self.send_header("Content-Range", f"bytes {start}-{len(PAYLOAD) - 1}/{len(PAYLOAD)}")
        else:
            self.send_response(200)
        body = PAYLOAD[start:]
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        if srv.drop_first:
            srv.drop_first = False
            self.wfile.write(body[: len(body) // 3])  # then the connection closes: a short read
            self.close_connection = True
            return
        self.wfile.write(body)


@pytest.fixture
def server():
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), _Handler)
    srv.requests, srv.ranges, srv.drop_first = [], True, False
    t = threading.Thread(target=srv.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    t.start()
    yield srv
    srv.shutdown()
    srv.server_close()
    t.join(timeout=5)


def _url(srv) -> str:
    return f"http://127.0.0.1:{srv.server_address[1]}/data.bin"


def test_http_download_resumes_after_a_dropped_connection(server, tmp_path):
    server.drop_first = True
    dest = dl.download(_url(server), tmp_path / "data.bin", size=len(PAYLOAD),
                       sha256=hashlib.sha256(PAYLOAD).hexdigest(), progress=False, backoff=0, timeout=5)
    assert dest.read_bytes() == PAYLOAD and not (tmp_path / "data.bin.part").exists()
    assert server.requests[0] is None and server.requests[1] == f"bytes={len(PAYLOAD) // 3}-"


def test_resume_from_an_earlier_partial_file(server, tmp_path):
    (tmp_path / "data.bin.part").write_bytes(PAYLOAD[:1000])
    dl.download(_url(server), tmp_path / "data.bin", progress=False, backoff=0, timeout=5)
    assert (tmp_path / "data.bin").read_bytes() == PAYLOAD and server.requests == ["bytes=1000-"]


def test_server_without_range_support_restarts(server, tmp_path):
    server.ranges = False
    (tmp_path / "data.bin.part").write_bytes(b"garbage!" * 10)
    dl.download(_url(server), tmp_path / "data.bin", progress=False, backoff=0, timeout=5)
    assert (tmp_path / "data.bin").read_bytes() == PAYLOAD


def test_complete_part_file_and_416(server, tmp_path):
    (tmp_path / "data.bin.part").write_bytes(PAYLOAD)
    dl.download(_url(server), tmp_path / "data.bin", progress=False, backoff=0, timeout=5)
    assert (tmp_path / "data.bin").read_bytes() == PAYLOAD and len(server.requests) == 1


def test_http_errors_and_size_mismatch(server, tmp_path):
    with pytest.raises(urllib.error.HTTPError):
        dl.download(_url(server).replace("data.bin", "missing"), tmp_path / "m.bin", progress=False, backoff=0)
    with pytest.raises(ValueError, match="announces"):
        dl.download(_url(server), tmp_path / "x.bin", size=len(PAYLOAD) + 1, progress=False, backoff=0)
    assert not (tmp_path / "x.bin").exists()


def test_unreachable_host_keeps_trying_then_fails(tmp_path):
    with pytest.raises(OSError, match="failed after 2 attempts"):
        dl.download("http://127.0.0.1:9/none", tmp_path / "n.bin", retries=1, backoff=0, timeout=2,
                    progress=False)


def test_file_url_download_and_verification(tmp_path):
    src = tmp_path / "src.bin"
    src.write_bytes(PAYLOAD)
    dest = dl.download(src.as_uri(), tmp_path / "out" / "copy.bin", size=len(PAYLOAD),
                       md5=hashlib.md5(PAYLOAD).hexdigest(), progress=False)
    assert dest.read_bytes() == PAYLOAD
    src.unlink()  # an existing, verified destination is not fetched again
    assert dl.download(src.as_uri(), dest, size=len(PAYLOAD), progress=False) == dest
    other = tmp_path / "other.bin"
    other.write_bytes(b"x" * 10)
    with pytest.raises(ValueError, match="sha256"):
        dl.download(other.as_uri(), tmp_path / "bad.bin", sha256="0" * 64, progress=False)
    assert not (tmp_path / "bad.bin").exists() and not (tmp_path / "bad.bin.part").exists()
    with pytest.raises(ValueError, match="expected 11"):
        dl.verify_file(other, size=11)


# ----------------------------------------------------------------------------- plans and messages


def test_plan_disk_space_and_confirm(tmp_path, capsys):
    res = [dl.Resource("a", "https://example.org/a.zip", "a.zip", approx_size=3 << 30, licence="CC BY-NC-SA 3.0"),
           dl.Resource("b", "https://example.org/b.mat", "b.mat", size=1234)]
    total = dl.print_plan(res, tmp_path)
    out = capsys.readouterr().out
    assert total == (3 << 30) + 1234
    assert "https://example.org/a.zip" in out and str(tmp_path / "a.zip") in out and "CC BY-NC-SA 3.0" in out
    assert "~3.2 GB" in out and "(1.2 kB)" in out
    with pytest.raises(OSError, match="not enough disk space"):
        dl.check_disk_space(tmp_path, 1 << 60)
    assert dl.confirm(res[1:], tmp_path) is True  # small: no question asked
    huge = [dl.Resource("h", "https://example.org/h", "h", approx_size=1 << 60)]
    with pytest.raises(OSError, match="disk space"):
        dl.confirm(huge, tmp_path, assume_yes=True)
    big = [dl.Resource("g", "https://example.org/g", "g", approx_size=2 << 30)]
    if dl.free_space(tmp_path) > 3 << 30:
        assert dl.confirm(big, tmp_path, assume_yes=True) is True
        assert dl.confirm(big, tmp_path, input_fn=lambda _: "y") is False  # not a terminal under pytest
    assert dl.human_size(None) == "unknown size" and dl.human_size(512) == "512 B"


# ----------------------------------------------------------------------------- safe extraction


def _tar(path: Path, members: list[tuple[tarfile.TarInfo, bytes | None]]) -> Path:
    with tarfile.open(path, "w:gz") as tf:
        for info, data in members:
            if data is not None:
                info.size = len(data)
                tf.addfile(info, pyio.BytesIO(data))
            else:
                tf.addfile(info)
    return path


def _info(name: str, kind=tarfile.REGTYPE, link: str = "") -> tarfile.TarInfo:
    ti = tarfile.TarInfo(name)
    ti.type, ti.linkname = kind, link
    return ti


def test_safe_extract_tar_ok(tmp_path):
    arc = _tar(tmp_path / "ok.tar.gz", [(_info("top", tarfile.DIRTYPE), None), (_info("top/a.txt"), b"hello"),
                                        (_info("top/link", tarfile.SYMTYPE, "a.txt"), None),
                                        (_info("top/hard", tarfile.LNKTYPE, "top/a.txt"), None)])
    files = dl.safe_extract(arc, tmp_path / "out", progress=False)
    assert (tmp_path / "out" / "top" / "a.txt").read_bytes() == b"hello"
    assert (tmp_path / "out" / "top" / "link").is_symlink()
    assert (tmp_path / "out" / "top" / "hard").read_bytes() == b"hello"
    assert files == [(tmp_path / "out" / "top" / "a.txt").resolve()]
    dl.extract_once(arc, tmp_path / "out2", progress=False)
    (tmp_path / "out2" / "top" / "a.txt").unlink()
    dl.extract_once(arc, tmp_path / "out2", progress=False)  # stamped: not extracted again
    assert not (tmp_path / "out2" / "top" / "a.txt").exists()


@pytest.mark.parametrize("evil, msg", [
    ((_info("../evil.txt"), b"x"), "path traversal"),
    ((_info("ok/../../evil.txt"), b"x"), "path traversal"),
    ((_info("/tmp/evil.txt"), b"x"), "absolute"),
    ((_info("link", tarfile.SYMTYPE, "../../evil"), None), "outside"),
    ((_info("link", tarfile.SYMTYPE, "/etc/passwd"), None), "absolute"),
    ((_info("hard", tarfile.LNKTYPE, "../evil.txt"), None), "hard link"),
    ((_info("dev", tarfile.CHRTYPE), None), "character device"),
    ((_info("fifo", tarfile.FIFOTYPE), None), "FIFO"),
])
def test_safe_extract_refuses_malicious_tar(tmp_path, evil, msg):
    arc = _tar(tmp_path / "evil.tar.gz", [(_info("fine.txt"), b"ok"), evil])
    target = tmp_path / "a" / "b" / "out"
    with pytest.raises(ValueError, match=msg):
        dl.safe_extract(arc, target, progress=False)
    assert not target.exists()  # nothing written at all, not even the harmless member
    assert not (tmp_path / "a" / "evil.txt").exists() and not (tmp_path / "a" / "b" / "evil.txt").exists()


def test_safe_extract_refuses_paths_through_links(tmp_path):
    arc = _tar(tmp_path / "through.tar", [(_info("d", tarfile.SYMTYPE, "."), None), (_info("d/x.txt"), b"x")])
    with pytest.raises(ValueError, match="goes through the link"):
        dl.safe_extract(arc, tmp_path / "out", progress=False)


def _zip(path: Path, entries: list[tuple[zipfile.ZipInfo | str, bytes]]) -> Path:
    with zipfile.ZipFile(path, "w") as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return path


def _zinfo(name: str, mode: int) -> zipfile.ZipInfo:
    zi = zipfile.ZipInfo(name)
    zi.external_attr = mode << 16
    return zi


def test_safe_extract_zip(tmp_path):
    arc = _zip(tmp_path / "ok.zip", [("depth_selection/val/a.png", b"png"), ("depth_selection/b.txt", b"1 2 3")])
    files = dl.safe_extract(arc, tmp_path / "out", progress=False)
    assert sorted(p.name for p in files) == ["a.png", "b.txt"]
    assert (tmp_path / "out" / "depth_selection" / "val" / "a.png").read_bytes() == b"png"


@pytest.mark.parametrize("entry, msg", [
    (("../evil.txt", b"x"), "path traversal"),
    (("a\\..\\..\\evil.txt", b"x"), "path traversal"),
    (("/abs/evil.txt", b"x"), "absolute"),
    ((_zinfo("link", stat.S_IFLNK | 0o777), b"../../etc"), "symbolic link"),
    ((_zinfo("dev", stat.S_IFCHR | 0o644), b""), "character device"),
])
def test_safe_extract_refuses_malicious_zip(tmp_path, entry, msg):
    arc = _zip(tmp_path / "evil.zip", [("fine.txt", b"ok"), entry])
    with pytest.raises(ValueError, match=msg):
        dl.safe_extract(arc, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists() and not (tmp_path / "evil.txt").exists()


def test_corrupt_archives(tmp_path):
    bad = tmp_path / "bad.tar.gz"
    bad.write_bytes(b"\x1f\x8b" + b"\0" * 50)
    with pytest.raises(ValueError, match="not a readable"):
        dl.safe_extract(bad, tmp_path / "out", progress=False)
    arc = _zip(tmp_path / "crc.zip", [("a.txt", b"hello world" * 100)])
    raw = bytearray(arc.read_bytes())
    i = raw.find(b"hello world")  # stored uncompressed: flip a data byte so that the CRC check fails
    assert i >= 0
    raw[i] ^= 0xFF
    arc.write_bytes(bytes(raw))
    with pytest.raises(zipfile.BadZipFile):
        dl.safe_extract(arc, tmp_path / "out2", progress=False)


# ----------------------------------------------------------------------------- the data scripts, offline

SCRIPTS = Path(__file__).resolve().parents[1] / "data_scripts"


def _script(name: str):
    import importlib.util

    spec = importlib.util.spec_from_file_location(name, SCRIPTS / f"{name}.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_dry_runs_list_the_official_urls(tmp_path, capsys):
    kitti, nyu = _script("prepare_kitti"), _script("prepare_nyuv2")
    assert kitti.main(["--root", str(tmp_path / "k"), "--what", "selection,depth,raw", "--dry-run"]) == 0
    out = capsys.readouterr().out
    for name in ("data_depth_selection.zip", "data_depth_annotated.zip", "data_depth_velodyne.zip"):
        assert f"https://s3.eu-central-1.amazonaws.com/avg-kitti/{name}" in out
    assert "CC BY-NC-SA 3.0" in out and "run --what depth first" in out
    assert kitti.raw_drive("2011_09_26_drive_0001_sync").url == \
        "https://s3.eu-central-1.amazonaws.com/avg-kitti/raw_data/2011_09_26_drive_0001/2011_09_26_drive_0001_sync.zip"
    assert nyu.main(["--root", str(tmp_path / "n"), "--what", "labeled,sequences", "--dry-run"]) == 0
    out = capsys.readouterr().out
    assert "http://horatio.cs.nyu.edu/mit/silberman/nyu_depth_v2/nyu_depth_v2_labeled.mat" in out
    assert "http://horatio.cs.nyu.edu/mit/silberman/indoor_seg_sup/splits.mat" in out
    assert "http://datasets.lids.mit.edu/sparse-to-dense/data/nyudepthv2.tar.gz" in out
    assert not (tmp_path / "k").exists() and not (tmp_path / "n").exists()  # a dry run writes nothing


def _zip_tree(path: Path, root: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w") as zf:
        for f in sorted(root.rglob("*")):
            if f.is_file():
                zf.write(f, f.relative_to(root).as_posix())


def test_prepare_kitti_from_a_file_mirror(tmp_path, capsys):
    from helpers import DRIVE, write_kitti_drive, write_selection

    staging, mirror, root = tmp_path / "staging", tmp_path / "mirror", tmp_path / "kitti"
    raw, dep, truth = write_kitti_drive(staging, ids_depth=[5, 6, 7], ids_rgb=range(13))
    for name, sub in (("data_depth_annotated.zip", "groundtruth"), ("data_depth_velodyne.zip", "velodyne_raw")):
        part = tmp_path / f"only_{sub}"
        for f in dep.rglob(f"proj_depth/{sub}/**/*.png"):
            dst = part / f.relative_to(dep)
            dst.parent.mkdir(parents=True, exist_ok=True)
            dst.write_bytes(f.read_bytes())
        _zip_tree(mirror / name, part)
    date = DRIVE[:10]
    calib = tmp_path / "calib"
    (calib / date).mkdir(parents=True)
    for f in (raw / date).glob("calib_*.txt"):
        (calib / date / f.name).write_bytes(f.read_bytes())
    _zip_tree(mirror / "raw_data" / f"{date}_calib.zip", calib)
    drive_only = tmp_path / "drive"
    (drive_only / date).mkdir(parents=True)
    (raw / date / DRIVE).rename(drive_only / date / DRIVE)
    _zip_tree(mirror / "raw_data" / DRIVE[:-5] / f"{DRIVE}.zip", drive_only)

    kitti = _script("prepare_kitti")
    rc = kitti.main(["--root", str(root), "--what", "depth,raw", "--mirror", mirror.as_uri(), "--yes", "--quiet"])
    assert rc == 0
    seq = io.read_sequence(root / "sequences" / "train" / f"{DRIVE}_image_02")
    assert len(seq) == 3
    np.testing.assert_array_equal(seq.frame(0).rgb, truth[5]["rgb"])
    assert "1 train and 0 val drives" in capsys.readouterr().out

    write_selection(tmp_path / "sel", [(DRIVE, 5, "image_02"), (DRIVE, 6, "image_02")])
    _zip_tree(mirror / "data_depth_selection.zip", tmp_path / "sel")
    rc = kitti.main(["--root", str(root), "--what", "selection", "--mirror", mirror.as_uri(), "--yes", "--quiet"])
    assert rc == 1  # only 2 of the official 1000 frames
    assert "expected 1000 files" in capsys.readouterr().err


def test_prepare_nyuv2_from_a_file_mirror(tmp_path, capsys):
    from helpers import mat5_bytes, nyu_frame, write_h5, write_official_layout

    mirror, root = tmp_path / "mirror", tmp_path / "nyu"
    mirror.mkdir()
    write_official_layout(mirror / "nyu_depth_v2_labeled.mat", n=3)
    (mirror / "splits.mat").write_bytes(mat5_bytes({"trainNdxs": (np.array([[1.0], [2.0]]), "uint8"),
                                               "testNdxs": (np.array([[3.0]]), "uint8")}))
    nyu = _script("prepare_nyuv2")
    assert nyu.main(["--root", str(root), "--mirror", mirror.as_uri(), "--yes", "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "3 images, expected 1449" in err and "1 test indices, expected 654" in err
    assert (root / "nyu_depth_v2_labeled.mat").is_file() and (root / "splits.mat").is_file()

    staging = tmp_path / "staging"
    for i in range(2):
        write_h5(staging / "nyudepthv2" / "train" / "bedroom_0001" / f"{i + 1:05d}.h5", *nyu_frame(i))
    (staging / "nyudepthv2" / "val" / "official").mkdir(parents=True)
    for i in range(654):
        (staging / "nyudepthv2" / "val" / "official" / f"{i + 1:05d}.h5").write_bytes(b"")
    with tarfile.open(mirror / "nyudepthv2.tar.gz", "w:gz") as tf:
        tf.add(staging / "nyudepthv2", arcname="nyudepthv2")
    rc = nyu.main(["--root", str(root), "--what", "sequences", "--mirror-hdf5", (mirror / "nyudepthv2.tar.gz").as_uri(),
                   "--samples", "100", "--yes", "--quiet"])
    assert rc == 0
    seq = io.read_sequence(root / "sequences" / "train" / "bedroom_0001")
    assert len(seq) == 2 and int((seq.frame(1).sparse > 0).sum()) == 100
    assert "1 training scenes with 2 frames, 654 val/official frames" in capsys.readouterr().out
