"""Download machinery for the data scripts: resumable HTTP downloads, verification, safe extraction.

Nothing in the library downloads by itself; ``data_scripts/*.py`` call these functions. No notebook
teaches this module (it is infrastructure); ``data_scripts/README.md`` describes what each check guards.

* :func:`download` -- streams a URL (``http(s)://`` or ``file://``) to ``DEST.part`` with a progress
  bar, resumes an interrupted transfer with an HTTP ``Range`` request, retries, checks the byte count
  against the server's and the published size / checksum where one is known, then renames the file
  into place (so an existing ``DEST`` is always complete).
* :func:`safe_extract` -- extracts a tar (any compression) or zip archive only after checking every
  member: no absolute paths, no ``..``, no path through a link, no link pointing out of the target, no
  device files or FIFOs. Nothing is written unless every member passes.
* :func:`print_plan`, :func:`check_disk_space`, :func:`confirm` -- the ``--dry-run`` plan and the disk
  space / licence message shown before a large download.
"""

from __future__ import annotations

import http.client
import os
import posixpath
import re
import shutil
import socket
import stat
import sys
import tarfile
import time
import urllib.error
import urllib.request
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from ..utils import file_digest, progress_bar

__all__ = ["Resource", "human_size", "free_space", "check_disk_space",
           "print_plan", "confirm", "verify_file", "download", "archive_members",
           "check_member_names", "safe_extract", "extract_once", "iter_files", "add_common_arguments"]

USER_AGENT = "selfdeco_lite-data-scripts/0.1 (+urllib)"


@dataclass(frozen=True)
class Resource:
    """One file to fetch.

    Attributes:
        name: short identifier (``"nyuv2-labeled"``).
        url: where it is published.
        filename: the local file name.
        approx_size: approximate size in bytes as stated by the publisher (for planning and the disk
            space check only; never used to verify).
        size: the exact size in bytes, when published (verified).
        sha256, md5: a published checksum, when there is one (verified).
        licence: the licence / terms line shown before downloading.
        note: anything else the user should know (registration, mirrors, ...).
    """

    name: str
    url: str
    filename: str
    approx_size: int | None = None
    size: int | None = None
    sha256: str | None = None
    md5: str | None = None
    licence: str = ""
    note: str = ""


# ----------------------------------------------------------------------------- progress, sizes, plans


def human_size(n: float | None) -> str:
    """Decimal units, as publishers state sizes: ``2_800_000_000 -> '2.8 GB'``; ``None -> 'unknown size'``."""
    if n is None:
        return "unknown size"
    n = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if abs(n) < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def free_space(path: str | os.PathLike) -> int:
    """Free bytes on the file system that holds ``path`` (or its nearest existing parent)."""
    p = Path(path).absolute()
    while not p.exists():
        p = p.parent
    return shutil.disk_usage(p).free


def check_disk_space(dest: str | os.PathLike, needed: int, margin: float = 1.1) -> None:
    """Raise ``OSError`` unless ``dest``'s file system has ``margin x needed`` bytes free."""
    free = free_space(dest)
    if free < needed * margin:
        raise OSError(f"not enough disk space under {dest}: need about {human_size(needed * margin)} "
                      f"({human_size(needed)} + {int(round((margin - 1) * 100))}% margin), {human_size(free)} free")


def print_plan(resources: Sequence[Resource], dest: str | os.PathLike, extra: Sequence[str] = (),
               file=None) -> int:
    """Print what would be fetched, from where, to where, how big and under which terms.

    Returns:
        The total approximate size in bytes (unknown sizes count 0).
    """
    out = file or sys.stdout
    dest = Path(dest)
    total = 0
    for r in resources:
        size = r.size if r.size is not None else r.approx_size
        total += size or 0
        exists = " [already downloaded]" if (dest / r.filename).is_file() else ""
        print(f"  {r.name}: {r.url}\n      -> {dest / r.filename}  ({'~' if r.size is None else ''}"
              f"{human_size(size)}){exists}", file=out)
        if r.licence:
            print(f"      licence: {r.licence}", file=out)
        if r.note:
            print(f"      note: {r.note}", file=out)
    for line in extra:
        print(f"  {line}", file=out)
    print(f"  total: ~{human_size(total)}; free under {dest}: {human_size(free_space(dest))}", file=out)
    return total


def confirm(resources: Sequence[Resource], dest: str | os.PathLike, assume_yes: bool = False,
            large: int = 1 << 30, input_fn: Callable[[str], str] = input, file=None) -> bool:
    """The message before a download: sizes, free space, licences; asks when the total exceeds ``large``.

    Raises ``OSError`` when the disk is too small. Returns ``True`` to go ahead: always with
    ``assume_yes``, after a "y" from ``input_fn`` on an interactive terminal, ``False`` otherwise.
    """
    out = file or sys.stdout
    todo = [r for r in resources if not (Path(dest) / r.filename).is_file()]
    if not todo:
        return True
    print("About to download:", file=out)
    total = print_plan(todo, dest, file=out)
    check_disk_space(dest, total)
    print("By downloading you accept the licences above; the data sets are for research use. Extraction "
          "needs about as much space again (delete the archives afterwards with --delete-archives).", file=out)
    if total < large or assume_yes:
        return True
    if not sys.stdin or not sys.stdin.isatty():
        print("not an interactive terminal: re-run with --yes to start the download", file=out)
        return False
    return input_fn(f"Download ~{human_size(total)}? [y/N] ").strip().lower() in ("y", "yes")


# ----------------------------------------------------------------------------- verification


def verify_file(path: str | os.PathLike, size: int | None = None, sha256: str | None = None,
                md5: str | None = None) -> None:
    """Raise ``ValueError`` if ``path`` has another size or checksum than the given (published) ones."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"file to verify not found: {path}")
    got = path.stat().st_size
    if size is not None and got != size:
        raise ValueError(f"{path}: {got} bytes, expected {size} (truncated or a different file)")
    for algo, want in (("sha256", sha256), ("md5", md5)):
        if want is not None:
            digest = file_digest(path, algo)
            if digest.lower() != want.lower():
                raise ValueError(f"{path}: {algo} {digest} does not match the published {want}")


# ----------------------------------------------------------------------------- download


_TRANSIENT = (urllib.error.URLError, http.client.HTTPException, ConnectionError, socket.timeout, TimeoutError)


def _total_from_headers(headers, status: int | None, offset: int) -> int | None:
    if status == 206:
        m = re.match(r"bytes (\d+)-(\d+)/(\d+|\*)", headers.get("Content-Range", ""))
        if m and m.group(3) != "*":
            return int(m.group(3))
    length = headers.get("Content-Length")
    if length is None:
        return None
    return int(length) + (offset if status == 206 else 0)


def download(url: str, dest: str | os.PathLike, size: int | None = None, sha256: str | None = None,
             md5: str | None = None, progress: bool | None = None, retries: int = 5, timeout: float = 60.0,
             backoff: float = 2.0, chunk_size: int = 1 << 20, opener: Callable = urllib.request.urlopen) -> Path:
    """Fetch ``url`` to ``dest``, resuming a previous partial download.

    Bytes go to ``dest + ".part"``. A later call (or a retry after a dropped connection) asks the
    server for the rest with ``Range: bytes=<have>-``; a server that answers 200 instead of 206 (or a
    ``file://`` URL) makes the transfer start over. The transfer is complete when the bytes received
    match the server's ``Content-Length`` / ``Content-Range`` total; then the published ``size`` /
    ``sha256`` / ``md5`` (where given) are checked and the file is renamed to ``dest``. An existing
    ``dest`` is verified (when a size or checksum is given) and returned without downloading.

    Args:
        url: ``http://``, ``https://`` or ``file://``.
        dest: the local file.
        size, sha256, md5: published size / checksums to verify, if any.
        progress: a progress bar on stderr (default: on unless ``SELFDECO_PROGRESS=0``).
        retries: attempts after transient network errors or short reads, each resuming.
        timeout: socket timeout in seconds.
        backoff: seconds to wait before retry ``k`` is ``backoff * k``.
        opener: ``urllib.request.urlopen`` or a function with its signature ``(request, timeout=...)``
            (a fake server in tests).

    Returns:
        ``dest`` as a ``Path``.

    Raises:
        ValueError: size or checksum mismatch (the partial file is removed).
        urllib.error.HTTPError: a non-transient HTTP error (404, 403, ...).
        OSError: the transfer kept failing after ``retries`` attempts (the ``.part`` file is kept).
    """
    dest = Path(dest)
    if dest.is_file():
        verify_file(dest, size, sha256, md5)
        return dest
    dest.parent.mkdir(parents=True, exist_ok=True)
    part = dest.with_name(dest.name + ".part")
    last_error: Exception | None = None
    for attempt in range(retries + 1):
        if attempt:
            time.sleep(backoff * attempt)
        offset = part.stat().st_size if part.is_file() else 0
        if size is not None and offset > size:
            part.unlink()
            offset = 0
        if size is not None and offset == size:
            break
        headers = {"User-Agent": USER_AGENT}
        if offset:
            headers["Range"] = f"bytes={offset}-"
        try:
            resp = opener(urllib.request.Request(url, headers=headers), timeout=timeout)
        except urllib.error.HTTPError as e:
            if e.code == 416 and offset:  # nothing left to send: the part file may already be complete
                m = re.match(r"bytes \*/(\d+)", e.headers.get("Content-Range", "") or "")
                if m and int(m.group(1)) == offset:
                    break
                part.unlink()
                last_error = e
                continue
            if 500 <= e.code < 600:
                last_error = e
                continue
            raise
        except _TRANSIENT as e:
            last_error = e
            continue
        with resp:
            status = getattr(resp, "status", None)
            resumed = bool(offset) and status == 206
            if offset and not resumed:
                offset = 0  # the server ignored Range: start over
            total = _total_from_headers(resp.headers, status, offset)
            if size is not None and total is not None and total != size:
                raise ValueError(f"{url}: the server announces {total} bytes but {size} are published; "
                                 "not downloading a different file")
            bar = progress_bar(total=total, desc=dest.name, enabled=progress, initial=offset, unit="B",
                           unit_scale=True, unit_divisor=1024)
            try:
                with open(part, "ab" if resumed else "wb") as f:
                    while True:
                        block = resp.read(chunk_size)
                        if not block:
                            break
                        f.write(block)
                        bar.update(len(block))
            except _TRANSIENT as e:
                last_error = e
                continue
            finally:
                bar.close()
        have = part.stat().st_size
        if total is None or have == total:
            break
        last_error = OSError(f"short read: {have} of {total} bytes")
    else:
        raise OSError(f"download of {url} failed after {retries + 1} attempts ({last_error}); "
                      f"re-run to resume from {part}")
    try:
        verify_file(part, size, sha256, md5)
    except ValueError:
        part.unlink()
        raise
    os.replace(part, dest)
    return dest


# ----------------------------------------------------------------------------- safe extraction


def _is_absolute(name: str) -> bool:
    return name.startswith(("/", "\\")) or bool(re.match(r"^[A-Za-z]:", name))


def _parts(name: str) -> list[str]:
    return [p for p in re.split(r"[/\\]", name) if p not in ("", ".")]


def check_member_names(members: Sequence[tuple[str, str, str | None]]) -> None:
    """Check archive members before anything is written; raise ``ValueError`` naming the first bad one.

    Args:
        members: ``(name, kind, link_target)`` with ``kind`` in ``"file"``, ``"dir"``, ``"symlink"``,
            ``"hardlink"`` or anything else (refused: devices, FIFOs, ...).

    Rules: a name is relative, has no ``..`` component and does not pass through a member that is a
    link; a symbolic link's target is relative and stays inside the target folder when resolved from
    the link's folder; a hard link's target is a safe member name.
    """
    links = set()
    for name, kind, target in members:
        if kind not in ("file", "dir", "symlink", "hardlink"):
            raise ValueError(f"unsafe archive member {name!r}: {kind} entries (devices, FIFOs, ...) are refused")
        if not name or _is_absolute(name):
            raise ValueError(f"unsafe archive member {name!r}: absolute path")
        parts = _parts(name)
        if ".." in parts:
            raise ValueError(f"unsafe archive member {name!r}: '..' in the path (path traversal)")
        for i in range(1, len(parts)):
            if "/".join(parts[:i]) in links:
                raise ValueError(f"unsafe archive member {name!r}: its path goes through the link "
                                 f"{'/'.join(parts[:i])!r}")
        if kind == "symlink":
            if not target or _is_absolute(target):
                raise ValueError(f"unsafe archive member {name!r}: symbolic link to the absolute path {target!r}")
            resolved = posixpath.normpath(posixpath.join(posixpath.dirname("/".join(parts)), target.replace("\\", "/")))
            if resolved == ".." or resolved.startswith("../"):
                raise ValueError(f"unsafe archive member {name!r}: symbolic link {target!r} points outside "
                                 "the target folder")
            links.add("/".join(parts))
        elif kind == "hardlink":
            if not target or _is_absolute(target) or ".." in _parts(target):
                raise ValueError(f"unsafe archive member {name!r}: hard link to {target!r} outside the archive")
            links.add("/".join(parts))


def _tar_kind(m: tarfile.TarInfo) -> str:
    if m.isreg():
        return "file"
    if m.isdir():
        return "dir"
    if m.issym():
        return "symlink"
    if m.islnk():
        return "hardlink"
    return {tarfile.CHRTYPE: "character device", tarfile.BLKTYPE: "block device",
            tarfile.FIFOTYPE: "FIFO"}.get(m.type, f"type {m.type!r}")


def _zip_kind(info: zipfile.ZipInfo) -> str:
    mode = info.external_attr >> 16
    if info.is_dir():
        return "dir"
    fmt = stat.S_IFMT(mode)
    if fmt in (0, stat.S_IFREG):
        return "file"
    if fmt == stat.S_IFLNK:
        return "symbolic link (zip)"  # zipfile would write the link text as a file; data sets have none
    return {stat.S_IFCHR: "character device", stat.S_IFBLK: "block device", stat.S_IFIFO: "FIFO",
            stat.S_IFSOCK: "socket"}.get(fmt, f"mode {oct(fmt)}")


def archive_members(archive: str | os.PathLike) -> list[tuple[str, str, str | None]]:
    """``(name, kind, link_target)`` for every member of a tar or zip archive (see :func:`check_member_names`)."""
    archive = Path(archive)
    if not archive.is_file():
        raise FileNotFoundError(f"archive not found: {archive}")
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            return [(i.filename, _zip_kind(i), None) for i in zf.infolist()]
    try:
        with tarfile.open(archive, "r:*") as tf:
            return [(m.name, _tar_kind(m), m.linkname or None) for m in tf.getmembers()]
    except tarfile.TarError as e:
        raise ValueError(f"{archive}: not a readable tar or zip archive ({e})") from None


def safe_extract(archive: str | os.PathLike, dest: str | os.PathLike, progress: bool | None = None) -> list[Path]:
    """Extract a tar (``.tar``, ``.tar.gz``, ``.tgz``, ``.tar.bz2``, ``.tar.xz``) or zip archive safely.

    Every member is checked first (:func:`check_member_names`): a single unsafe member -- an absolute
    path, ``..``, a path through a link, a link pointing outside ``dest``, a device file or FIFO --
    refuses the whole archive with ``ValueError`` before anything is written. Tar members are then
    extracted with Python's ``"data"`` filter as a second line of defence (it also drops set-uid bits);
    zip members have their CRC checked as they are read (``zipfile.BadZipFile`` on corruption), and
    gzip streams their checksum.

    Returns:
        The extracted regular files (absolute paths).
    """
    archive, dest = Path(archive), Path(dest)
    members = archive_members(archive)
    check_member_names(members)
    dest.mkdir(parents=True, exist_ok=True)
    root = dest.resolve()
    out = []
    if zipfile.is_zipfile(archive):
        with zipfile.ZipFile(archive) as zf:
            for info in progress_bar(zf.infolist(), desc=f"extract {archive.name}", enabled=progress):
                zf.extract(info, root)
                if not info.is_dir():
                    out.append(root.joinpath(*_parts(info.filename)))
        return out
    with tarfile.open(archive, "r:*") as tf:
        for m in progress_bar(tf, total=len(members), desc=f"extract {archive.name}", enabled=progress):
            if hasattr(tarfile, "data_filter"):
                tf.extract(m, root, filter="data")
            else:  # pragma: no cover - Python < 3.11.4; our own checks above still apply
                tf.extract(m, root)
            if m.isreg():
                out.append(root.joinpath(*_parts(m.name)))
    return out


def extract_once(archive: str | os.PathLike, dest: str | os.PathLike, progress: bool | None = None) -> Path:
    """:func:`safe_extract` unless ``dest/.extracted-<archive name>`` says it was done; returns ``dest``."""
    archive, dest = Path(archive), Path(dest)
    stamp = dest / f".extracted-{archive.name}"
    if stamp.is_file():
        return dest
    files = safe_extract(archive, dest, progress=progress)
    stamp.write_text(f"{len(files)} files from {archive.name}\n")
    return dest


def iter_files(root: str | os.PathLike, suffix: str) -> Iterator[Path]:
    """Sorted files under ``root`` ending with ``suffix`` (used for the expected-count checks)."""
    return iter(sorted(p for p in Path(root).rglob(f"*{suffix}") if p.is_file()))


def add_common_arguments(parser, archives: str = "each archive") -> None:
    """The flags every data script shares: ``--dry-run``, ``--yes``, ``--delete-archives``, ``--quiet``."""
    parser.add_argument("--dry-run", action="store_true", help="list what would be fetched and where, then stop")
    parser.add_argument("--yes", action="store_true", help="do not ask before large downloads")
    parser.add_argument("--delete-archives", action="store_true", help=f"delete {archives} once extracted")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
