"""The errors a user sees.  Each one is a sentence naming where and what was expected.

The CLI maps them to exit codes: ManifestError, OutputError -> 2, InputError / StageError -> 1.
"""

from __future__ import annotations

import errno
import os
import resource
import shutil
from pathlib import Path

#: Local names under which a failing write's path is found in the innermost frames.
_PATH_LOCALS = ("path", "tmp", "dest", "file", "filename", "out", "self")


def os_error_path(e: OSError) -> str | None:
    """The path an OSError is about: its ``filename``, else the innermost frame's file being written
    (zarr's and numpy's writers raise ENOSPC without one; Path.write_text's ``self``, open()'s file)."""
    if e.filename is not None:
        return os.fspath(e.filename) if isinstance(e.filename, os.PathLike) else str(e.filename)
    tb, frames = e.__traceback__, []
    while tb is not None:
        frames.append(tb.tb_frame)
        tb = tb.tb_next
    for frame in reversed(frames):
        for name in _PATH_LOCALS:
            v = frame.f_locals.get(name)
            if isinstance(v, (str, os.PathLike)) and (name != "self" or isinstance(v, os.PathLike)):
                return os.fspath(v)
    return None


def named_os_error(e: OSError) -> OSError:
    """``e`` as an OSError that carries its path and its cause across a process boundary.

    A worker's error reaches the user pickled, without the frames :func:`os_error_path` reads, so
    the worker names the path on the error.  numpy's writers report a short write on a full disk
    as ``OSError('65536 requested and 32240 written')``, with no errno: where the file's disk is
    then (nearly) full, or the file has reached the process's file size limit, it gets ENOSPC or
    EFBIG.  Call it where the write failed, before its partial file is removed."""
    path = os_error_path(e)
    code, why = e.errno, e.strerror or str(e) or type(e).__name__
    if code is None and path is not None:
        if _free_bytes(path) < 1 << 20:
            code, why = errno.ENOSPC, f"No space left on device ({why})"
        elif _at_size_limit(path):
            code, why = errno.EFBIG, f"File too large ({why})"
    if path == e.filename and code == e.errno:
        return e
    return OSError(code, why, path) if path is not None else OSError(code, why)


def _free_bytes(path: str) -> float:
    p = Path(path)
    while not p.exists() and p != p.parent:
        p = p.parent
    try:
        return shutil.disk_usage(p).free
    except OSError:
        return float("inf")


def _at_size_limit(path: str) -> bool:
    try:
        soft = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
        return soft != resource.RLIM_INFINITY and os.path.getsize(path) >= soft
    except (ImportError, OSError, ValueError):
        return False


class InputError(Exception):
    """Bad source data: names the file, the frame (when there is one) and what was expected.

    ``frames`` is how many frames the problem costs when the caller skips it
    (``--on-error skip``): one bad image costs 1, a truncated file all of its frames.
    """

    def __init__(self, file: str | Path, expected: str, frame: int | None = None, frames: int = 1):
        self.file = str(file)
        self.frame = frame
        self.expected = expected
        self.frames = frames
        at = f" frame {frame}" if frame is not None else ""
        super().__init__(f"{self.file}{at}: {expected}")

    def __reduce__(self):  # picklable across worker processes
        return (InputError, (self.file, self.expected, self.frame, self.frames))

    def as_skip(self) -> dict:
        return {"file": self.file, "frame": self.frame, "frames": self.frames, "reason": self.expected}


class StageError(Exception):
    """A stage cannot run (a missing or incompatible input store, a refused option)."""


class StoreError(StageError):
    """A store is missing, unfinished, damaged, or of an unknown schema."""


class OutputError(StageError):
    """An output path the run may not write: it is, holds or lies inside an input, or it is an
    existing folder that is not this stage's own output (writing would destroy it).  A usage
    error: the CLI exits 2."""
