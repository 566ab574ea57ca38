"""What a finished output holds: its file manifest, the checks on open, ``exaug verify``.

Zarr reads a missing chunk as its fill value, so a store that lost a file (a partial copy,
a full disk, a stray ``rm``) would otherwise train on black frames without a word.  Every
store records its files, and readers compare against that record:

* ``_files.json`` beside ``_stage.json``: ``{"format": "exaug.files/1", "files": {REL:
  {"size": BYTES, "sha256": HEX}}}`` for every file of the output except those two.  It is
  written by :class:`~exaug.pipeline.stores.StoreWriter` on close and completed by the
  runner just before it writes ``_stage.json`` (so files a stage adds after the store,
  and outputs that are not zarr stores, are covered too).
* It is a file of its own, not a field of ``_stage.json``: it is a pure function of the
  output's bytes (sorted keys, no timings), so two runs with the same inputs write the same
  manifest and the byte-for-byte comparisons of outputs cover it; and the report, which
  every plan and ``exaug status`` reads, stays small.
* On open (:func:`check_files`, called by every :class:`~exaug.pipeline.stores.ReplayStore`
  and by the runner's cache check) each recorded file must exist with its recorded size:
  one ``stat`` per file.  ``exaug verify`` also re-hashes the contents.
* ``exaug verify`` checks the tree both ways: a file the manifest does not list is an error too
  (zarr reads any chunk file it finds, so one left by a copy over an older store changes the
  data).  It reads only regular files inside the store, found without following links (never a
  recorded ``../`` path, a link out, a FIFO or a device), and it checks that ``_files.json`` is
  the one the runner published: ``_stage.json`` records its sha256 (``file_manifest.sha256``).

Problems name the store, the array (the zarr node the file belongs to) and the file.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import stat
import uuid
from pathlib import Path

import click

from exaug.pipeline.errors import StoreError

FILES_MANIFEST = "_files.json"
MANIFEST_FORMAT = "exaug.files/1"
#: Not covered by the manifest: the runner's report (it holds timings) and the manifest itself.
UNLISTED = ("_stage.json", FILES_MANIFEST)


def _walk(root: Path):
    """Relative POSIX paths of the files under ``root`` (sorted), minus :data:`UNLISTED` at the top."""
    out = []
    for dirpath, dirs, files in os.walk(root):
        dirs.sort()
        rel_dir = Path(dirpath).relative_to(root)
        for name in sorted(files):
            rel = (rel_dir / name).as_posix()
            if rel in UNLISTED or ".tmp-" in name:
                continue
            out.append(rel)
    return out


def _open_regular(path: Path) -> int:
    """A read descriptor of ``path``, which must be a regular file reached without following a final
    link (``OSError`` otherwise): a link planted in an output, a FIFO or ``/dev/zero`` is never read."""
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
    if not stat.S_ISREG(os.fstat(fd).st_mode):
        os.close(fd)
        raise OSError(errno.EINVAL, "not a regular file", str(path))
    return fd


def read_regular(path: Path) -> bytes | None:
    """The bytes of ``path`` when it is a regular file (see :func:`_open_regular`), else None."""
    try:
        fd = _open_regular(path)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as fh:
        return fh.read()


def _hash_file(path: Path, fsync: bool = False) -> tuple[int, str]:
    h = hashlib.sha256()
    size = 0
    fd = _open_regular(path)
    try:
        while True:
            buf = os.read(fd, 1 << 20)
            if not buf:
                break
            h.update(buf)
            size += len(buf)
        if fsync:
            # Renames are atomic, but without a flush a power cut can still publish empty files.
            try:
                os.fsync(fd)
            except OSError:
                pass
    finally:
        os.close(fd)
    return size, h.hexdigest()


def hash_file(path: str | Path, fsync: bool = False) -> tuple[int, str]:
    """(size, sha256 hex) of the regular file ``path``; ``fsync`` flushes it to disk first."""
    return _hash_file(Path(path), fsync=fsync)


def load_manifest(root: str | Path) -> dict | None:
    """The ``files`` table of ``root``'s manifest, or None when it has none (or an unreadable one)."""
    body = read_regular(Path(root) / FILES_MANIFEST)
    try:
        d = json.loads(body) if body is not None else None
    except ValueError:
        return None
    if not isinstance(d, dict) or d.get("format") != MANIFEST_FORMAT or not isinstance(d.get("files"), dict):
        return None
    return d["files"]


def manifest_digest(root: str | Path) -> str | None:
    """The sha256 of ``root``'s ``_files.json`` as it is on disk (None: there is none, or not a regular file)."""
    body = read_regular(Path(root) / FILES_MANIFEST)
    return hashlib.sha256(body).hexdigest() if body is not None else None


def write_manifest(root: str | Path, fsync: bool = False, reuse: bool = False, known: dict | None = None) -> dict:
    """Record every file under ``root``: size and sha256.  Returns ``{"files": n, "bytes": total,
    "sha256": the manifest's own digest}``, which the runner records in ``_stage.json`` (so an edited
    or swapped ``_files.json`` fails ``exaug verify``).

    ``reuse``: keep the entries of an existing manifest whose file still has the recorded
    size (the runner completes the manifest ``StoreWriter.close`` wrote without hashing the
    store twice); a recorded file that has gone raises :class:`StoreError`, so an output
    that lost a file between its writer and its publication is never published.

    ``known``: {REL: {"size", "sha256"}} of files hashed where they were written (a partition's
    shard files, a copied store's files), taken when the file has that size.
    """
    root = Path(root)
    old = (load_manifest(root) or {}) if reuse else {}
    given = dict(known or {})
    names = _walk(root)
    gone = sorted(set(old) - set(names))
    if gone:
        raise StoreError(f"{root}: {describe(gone[0], old)} vanished before the output was published")
    files = {}
    total = 0
    for rel in names:
        p = root / rel
        ent = old.get(rel) or given.get(rel)
        if ent is not None and p.stat().st_size == ent["size"]:
            ent = {"size": int(ent["size"]), "sha256": ent["sha256"]}
            files[rel] = ent
            if fsync:
                _fsync(p)
        else:
            size, digest = _hash_file(p, fsync=fsync)
            files[rel] = {"size": size, "sha256": digest}
        total += files[rel]["size"]
    body = json.dumps({"format": MANIFEST_FORMAT, "hash": "sha256", "files": files}, sort_keys=True, indent=1)
    tmp = root / f"{FILES_MANIFEST}.tmp-{uuid.uuid4().hex[:8]}"
    tmp.write_text(body + "\n")
    os.replace(tmp, root / FILES_MANIFEST)
    return {"files": len(files), "bytes": total, "sha256": hashlib.sha256((body + "\n").encode()).hexdigest()}


def _fsync(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
    except OSError:
        pass


def node_of(rel: str, files: dict) -> str | None:
    """The zarr node (array or group path) a file belongs to: its nearest folder with a zarr.json."""
    parts = rel.split("/")
    for k in range(len(parts) - 1, 0, -1):
        node = "/".join(parts[:k])
        if f"{node}/zarr.json" in files:
            return node
    return None


def describe(rel: str, files: dict) -> str:
    """``array data/image, file c/0/0/0/0`` (or ``file total.txt`` outside any array)."""
    node = node_of(rel, files)
    if node is None:
        return f"file {rel}" if rel != "zarr.json" else "the store's metadata (zarr.json)"
    inner = rel[len(node) + 1:]
    what = "metadata" if inner == "zarr.json" else "chunk file"
    return f"array {node}: {what} {inner}"


def _in_store(rel: str) -> bool:
    """True when the recorded path ``rel`` names a file inside the store (relative, no ``..``)."""
    parts = rel.split("/")
    return bool(rel) and not rel.startswith("/") and "\\" not in rel and all(p not in ("", ".", "..") for p in parts)


def _bookkeeping(rel: str) -> bool:
    """exaug's own files, which the manifest does not list (see :func:`_walk`)."""
    return rel in UNLISTED or ".tmp-" in rel.rsplit("/", 1)[-1]


_KINDS = ((stat.S_ISLNK, "a symbolic link"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"),
          (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"))


def _tree(root: Path) -> tuple[dict[str, int], dict[str, str]]:
    """What is under ``root``, found without following links: ({rel: size} of the regular files,
    {rel: what it is} of everything else that is not a folder)."""
    regular, odd = {}, {}
    for dirpath, dirs, names in os.walk(root):  # a linked folder is listed among dirs, never entered
        rel_dir = Path(dirpath).relative_to(root)
        for name in dirs + names:
            st = os.lstat(os.path.join(dirpath, name))
            rel = (rel_dir / name).as_posix()
            if stat.S_ISREG(st.st_mode):
                regular[rel] = st.st_size
            elif not stat.S_ISDIR(st.st_mode):
                odd[rel] = next((what for test, what in _KINDS if test(st.st_mode)), "not a regular file")
    return regular, odd


def problems(root: str | Path, hashes: bool = False, files: dict | None = None) -> list[str]:
    """What is wrong with ``root`` against its manifest (empty: intact).  One line per damaged file.

    ``hashes`` (``exaug verify``): also re-hash every file, and check the tree both ways: a file the
    manifest does not list, a link or anything but a regular file is a problem too, and only regular
    files inside the store are read."""
    root = Path(root)
    files = load_manifest(root) if files is None else files
    if files is None:
        return [f"no file manifest ({FILES_MANIFEST}): not a finished exaug output, or one written before "
                "outputs recorded their files"]
    if hashes:
        return _full_problems(root, files)
    out = []
    for rel in sorted(files):
        ent = files[rel]
        if not _in_store(rel):
            out.append(f"file {rel!r} is recorded with a path outside the store")
            continue
        p = root / rel
        try:
            size = p.stat().st_size
        except OSError:
            out.append(f"{describe(rel, files)} is missing (recorded {ent['size']} bytes)")
            continue
        if size != ent["size"]:
            out.append(f"{describe(rel, files)} is {size} bytes, recorded {ent['size']} (truncated or rewritten)")
    return out


def _full_problems(root: Path, files: dict) -> list[str]:
    regular, odd = _tree(root)
    out = []
    for rel in sorted(files):
        ent = files[rel]
        if rel in odd:
            out.append(f"{describe(rel, files)} is {odd[rel]}, not a regular file (not read)")
        elif rel not in regular:
            out.append(f"file {rel!r} is recorded with a path outside the store (not read)" if not _in_store(rel)
                       else f"{describe(rel, files)} is missing (recorded {ent['size']} bytes)")
        elif regular[rel] != ent["size"]:
            out.append(f"{describe(rel, files)} is {regular[rel]} bytes, recorded {ent['size']} "
                       "(truncated or rewritten)")
        else:
            try:
                digest = _hash_file(root / rel)[1]
            except OSError as e:  # replaced since the walk
                out.append(f"{describe(rel, files)} could not be read ({e.strerror or e})")
                continue
            if digest != ent.get("sha256"):
                out.append(f"{describe(rel, files)}: its content differs from the recorded sha256 (corrupt)")
    for rel in sorted(set(regular) - set(files)):
        if not _bookkeeping(rel):
            out.append(f"{describe(rel, files)} is not listed in {FILES_MANIFEST} (zarr would read it: a stray "
                       "file, e.g. from a copy over an older output; remove it or re-run the stage)")
    for rel in sorted(set(odd) - set(files)):
        out.append(f"{describe(rel, files)} is {odd[rel]}: an output holds regular files only (not followed)")
    return out


def binding_problems(root: str | Path) -> tuple[list[str], str | None]:
    """(problems, note): does ``root``'s ``_files.json`` match the digest its ``_stage.json`` records?

    The note (not a problem) says when the report predates the digest, so nothing binds the two."""
    root = Path(root)
    body = read_regular(root / "_stage.json")
    if body is None:
        return ["no _stage.json (or not a regular file): an unfinished output, which no stage reads"], None
    try:
        rep = json.loads(body)
    except ValueError:
        return ["_stage.json is not valid JSON: re-run the stage that writes it"], None
    recorded = (rep.get("file_manifest") or {}).get("sha256") if isinstance(rep, dict) else None
    if recorded is None:
        return [], f"its _stage.json records no digest of {FILES_MANIFEST} (written before exaug recorded one)"
    if manifest_digest(root) != recorded:
        return [f"{FILES_MANIFEST} does not match the sha256 its _stage.json records: the file list was edited, "
                "or comes from another copy of the output; re-run the stage that writes it"], None
    return [], None


def check_files(root: str | Path, required: bool = True) -> dict | None:
    """Raise :class:`StoreError` naming the store, array and file when a recorded file is missing or has
    the wrong size (a stat per file, no reads).  ``required=False``: a store without a manifest passes.
    Returns the manifest's ``files`` table (None when there is none)."""
    root = Path(root)
    files = load_manifest(root)
    if files is None and not required:
        return None
    bad = problems(root, files=files)
    if bad:
        more = f" (and {len(bad) - 1} more problems; `exaug verify {root}` lists them)" if len(bad) > 1 else ""
        raise StoreError(f"{root}: damaged store: {bad[0]}{more}; re-run the stage that writes it")
    return files


def intact(root: str | Path) -> bool:
    """True when ``root`` has a manifest and every recorded file has its recorded size."""
    files = load_manifest(root)
    return files is not None and not problems(root, files=files)


# ----------------------------------------------------------------------------
# exaug verify


def _outputs_under(path: Path) -> list[Path]:
    """``path`` itself when it is a finished output, else every finished output below it."""
    if (path / "_stage.json").is_file() or (path / FILES_MANIFEST).is_file():
        return [path]
    found = []
    for dirpath, dirs, files in os.walk(path):
        dirs[:] = sorted(d for d in dirs if ".partial-" not in d)
        if "_stage.json" in files or FILES_MANIFEST in files:
            found.append(Path(dirpath))
            dirs[:] = []  # an output's own folders are not outputs
    return found


@click.command("verify")
@click.argument("stores", nargs=-1, required=True, type=click.Path(exists=True, file_okay=False, path_type=Path))
def verify_cmd(stores):
    """Check finished outputs (a store, or every output under a run folder) against their file
    manifests: every file present, with its recorded size and sha256; no file, link or other
    entry the manifest does not list; the manifest the one _stage.json records.  Exit 0 intact,
    1 damaged."""
    n_bad = n_ok = 0
    for arg in stores:
        outs = _outputs_under(arg)
        if not outs:
            click.echo(f"{arg}: no finished exaug outputs here (no _stage.json)", err=True)
            n_bad += 1
        for out in outs:
            files = load_manifest(out) or {}
            bound, note = binding_problems(out)
            bad = bound + problems(out, hashes=True)
            if bad:
                n_bad += 1
                for line in bad:
                    click.echo(f"DAMAGED {out}: {line}", err=True)
            else:
                n_ok += 1
                mb = sum(e["size"] for e in files.values()) / 1e6
                click.echo(f"ok      {out}  ({len(files)} files, {mb:.1f} MB, sha256)" + (f"; note: {note}" if note else ""))
    if n_bad:
        click.echo(f"{n_bad} damaged output(s), {n_ok} intact", err=True)
        raise SystemExit(1)


__all__ = ["FILES_MANIFEST", "binding_problems", "check_files", "intact", "load_manifest", "manifest_digest",
           "hash_file", "problems", "read_regular", "verify_cmd", "write_manifest"]
