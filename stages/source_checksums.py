"""Source checksums at ingest: the check a JPEG cannot give itself.

JPEG has no checksum, and most damage inside its entropy-coded data decodes without a word from
the decoder (``make bench``'s ``ingest_damage.*``: a single flipped bit passes 11 times in 12,
with a quarter of the image wrong on average).  Datasets that ship checksums, or a user who
records them once on the machine the data were collected on, can have ingest verify every
source file it reads.

The list is ``sha256sum``'s format, one file per line, paths relative to the dataset root::

    3a7bd3e2360a3d29eea436fcfb7e44c735d117c42d1c1835420b6b9942dd4f1b  gs_0001/0.jpg
    ...

``sha256sum`` writes it (``cd DATASET && find . -type f -print0 | xargs -0 sha256sum > SUMS``);
``./`` prefixes and ``*`` (binary mode) markers are accepted.  A source (a RECON file, a GNM/GS
trajectory folder, a KITTI sequence folder) is checked against the lines for its own path or
anything inside it, after it is opened and before any of its frames is decoded: a file that is
missing, not a regular file, or has another sha256 is an :class:`InputError` naming it (the
whole source is refused, or skipped under ``--on-error skip``).  Files the list does not name
are not checked.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from pathlib import Path, PurePosixPath

from exaug.pipeline.errors import InputError
from exaug.stages.ingest_common import MAX_TEXT_FILE_BYTES, read_source_file

_LINE = re.compile(r"^([0-9a-fA-F]{64}) [ *](.+)$")
_CHUNK = 1 << 20


def read_checksums(path: str | Path) -> dict[str, str]:
    """{relative POSIX path: lowercase sha256 hex} from a ``sha256sum`` list, or InputError naming
    the list and the line that is not ``<64 hex digits>  <relative path>``."""
    path = Path(path)
    # a regular file of bounded size: a FIFO or /dev/zero given as the list never hangs the run
    raw = read_source_file(path, "a readable UTF-8 sha256sum list", limit=MAX_TEXT_FILE_BYTES)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputError(path, f"a readable UTF-8 sha256sum list: {e}") from None
    out: dict[str, str] = {}
    for i, line in enumerate(text.splitlines(), 1):
        if not line.strip() or line.startswith("#"):
            continue
        m = _LINE.match(line)
        rel = PurePosixPath(m.group(2)) if m else None
        if m is None or rel.is_absolute() or ".." in rel.parts:
            raise InputError(path, f"line {i}: '<64 hex digits>  <path relative to the dataset root, no ..>', "
                             f"got {line[:80]!r}")
        key = rel.as_posix()  # drops a leading ./
        if key in out and out[key] != m.group(1).lower():
            raise InputError(path, f"line {i}: {key} is listed twice with different sha256")
        out[key] = m.group(1).lower()
    if not out:
        raise InputError(path, "a sha256sum list of at least one file, got none")
    return out


def digest(table: dict[str, str]) -> str:
    """sha256 of the list's content, order-free: what the ingest fingerprint records."""
    h = hashlib.sha256()
    for k in sorted(table):
        h.update(f"{table[k]}  {k}\n".encode())
    return h.hexdigest()


def _sha256(path: Path) -> str:
    fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_NOFOLLOW)
    with os.fdopen(fd, "rb") as fh:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise IsADirectoryError(path)
        h = hashlib.sha256()
        while chunk := fh.read(_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def verify_source(root: Path, rel: str, table: dict[str, str], listed_in: str, frames: int) -> int:
    """Check every listed file at or under ``rel`` (the source's path relative to ``root``)
    against ``table``; returns how many were checked.  InputError (costing ``frames``) naming the
    first file that is missing, not a regular file, or has another sha256."""
    prefix = rel.rstrip("/") + "/"
    n = 0
    for key in sorted(k for k in table if k == rel or k.startswith(prefix)):
        path = root / key
        try:
            got = _sha256(path)
        except FileNotFoundError:
            raise InputError(path, f"the file {listed_in} lists; it is missing", frames=frames) from None
        except OSError:
            raise InputError(path, f"a regular file, as {listed_in} lists it; got a link, folder or "
                             "special file", frames=frames) from None
        if got != table[key]:
            raise InputError(path, f"sha256 {table[key]} as {listed_in} lists it, got {got}: the file "
                             "changed after its checksum was recorded", frames=frames)
        n += 1
    return n
