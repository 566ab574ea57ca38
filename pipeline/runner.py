"""The stage contract and the runner: fingerprints, partitions, resume, reports.

A stage (see :class:`Stage`) declares its params, its inputs and one output
folder, lists its partitions and processes one partition at a time into a private
work folder.  The runner does the rest:

* **Fingerprint** = sha256 over (stage name, code version, params, config, input
  fingerprints).  An input is either another stage's output (its fingerprint is
  known from the plan, before anything runs) or a raw path (hashed from relative
  file names, sizes and mtimes: never absolute paths, so a moved tree stays cached).
* **Cache**: ``OUT/_stage.json`` with the same fingerprint means the stage is done.
* **Partitions** run through an :class:`~exaug.pipeline.executors.Executor`.  Each
  writes into ``.OUT.partial-<fp>/tmp/<key>-<nonce>/`` and becomes visible only by
  an atomic rename to ``.OUT.partial-<fp>/parts/<key>/`` after its ``_part.json``
  is written.  A kill at any moment loses at most the partitions in flight.
* **Finalize** assembles the parts into ``.OUT.partial-<fp>/final/``, records its
  files (``_files.json``, see :mod:`exaug.pipeline.integrity`), writes ``_stage.json``
  there last, and renames it to ``OUT``.  It runs in the driver, serially: partitions that
  cover whole zarr shards encode those shard files themselves
  (:class:`~exaug.pipeline.stores.PartShards`), so that finalize links them into place.
  ``OUT`` without ``_stage.json`` never exists, so a later stage can never read half an
  output; a cache hit also needs every recorded file present with its size, so a damaged
  output is rebuilt, never reused.
* **Ownership**: an existing ``OUT`` is replaced only when its ``_stage.json`` says this
  stage wrote it (or it is an empty folder); anything else, and an ``OUT`` that is, holds
  or lies inside an input, is refused with :class:`OutputError` (``overwrite=True``
  replaces a foreign folder, never an input).  Jobs that write their folder themselves
  (``exaug train``, ``exaug depth-train``) get the same check through :class:`JobOutput`
  and :func:`claim_output`: their own folder is the one holding their run, to resume.
* **Lock**: one writer per output.  ``.OUT.lock`` beside it holds an exclusive
  ``fcntl.flock`` for the whole run of the stage (the OS drops it when the process dies, so
  a killed run leaves no stale lock); a second writer says which PID holds it and waits,
  then finds the output cached.
* **Links**: the lock and the partial folder have predictable names, so the runner never
  follows a link there: the lock is opened with ``O_NOFOLLOW`` and must be a regular file with
  one name (it is truncated), and a link where the runner deletes or creates (the partial folder
  and its ``tmp/``, ``parts/``, ``final/``, ``old/``, ``state/``) is refused with
  :class:`OutputError`, so nothing outside ``OUT`` is emptied or written.

Disk layout while a stage runs::

    out/.gs.zarr.partial-3f2a.../
        parts/episode-0000/   _part.json + the stage's files
        tmp/episode-0001-9c1e/            (in flight; removed on resume)
        final/                            (being assembled)
    out/.gs.zarr.lock         the writer's lock (holds its PID)
    out/gs.zarr/              appears whole, _files.json and _stage.json inside
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import glob
import hashlib
import json
import os
import shutil
import stat
import sys
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar

from exaug.pipeline.errors import InputError, OutputError, StageError, named_os_error
from exaug.pipeline.executors import SerialExecutor
from exaug.pipeline.integrity import FILES_MANIFEST, intact, write_manifest
from exaug.pipeline.manifests import Field, ManifestError, validate
from exaug.pipeline.progress import Progress

STAGE_REPORT = "_stage.json"
PART_REPORT = "_part.json"


def canonical_json(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=_json_default)


def _json_default(o):
    if isinstance(o, Path):
        return str(o)
    if hasattr(o, "tolist"):
        return o.tolist()
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def sha256(text: str) -> str:
    return hashlib.sha256(text.encode()).hexdigest()


# ----------------------------------------------------------------------------
# Inputs


@dataclass(frozen=True)
class Input:
    """One input of a stage: a path plus how its fingerprint is known."""

    path: Path
    producer: "Stage | None" = None  # the stage that writes it, when it is a stage output
    store: bool = False  # a finished store made by an earlier run (fingerprint from its _stage.json)

    @classmethod
    def finished_store(cls, path: str | Path) -> "Input":
        """An input store that a stage of another run (or a stage CLI command) already wrote."""
        path = Path(path)
        if read_report(path) is None:
            raise StageError(f"{path}: not a finished store (no _stage.json); run the stage that writes it first")
        return cls(path, store=True)

    def fingerprint(self) -> str:
        if self.producer is not None:
            return self.producer.fingerprint()
        if self.store:
            rep = read_report(self.path)
            return rep.get("fingerprint", "unfinished") if rep else "unfinished"
        return raw_fingerprint(self.path)


def frame_blocks(n: int, block: int) -> list[tuple[int, int]]:
    """[a, b) frame ranges of at most ``block`` frames covering [0, n)."""
    return [(a, min(n, a + block)) for a in range(0, n, block)]


def frame_range_key(a: int, b: int) -> str:
    """The partition key ``frames-AAAAAAA-BBBBBBB`` of frames [a, b)."""
    return f"frames-{a:07d}-{b:07d}"


def partition_range(key: str) -> tuple[int, int]:
    """(a, b) of a :func:`frame_range_key` key."""
    _, a, b = key.split("-")
    return int(a), int(b)


def raw_fingerprint(path: Path) -> str:
    """Hash of a raw dataset tree: relative names, sizes and mtimes (like make/DVC)."""
    path = Path(path)
    if not path.exists():
        return "missing"
    h = hashlib.sha256()
    if path.is_file():
        st = path.stat()
        h.update(f"{path.name}\0{st.st_size}\0{st.st_mtime_ns}".encode())
        return h.hexdigest()
    for root, dirs, files in os.walk(path):
        dirs.sort()
        # Our own bookkeeping (stage reports, partial folders) is not source data.
        dirs[:] = [d for d in dirs if ".partial-" not in d]
        for name in sorted(files):
            if name in (STAGE_REPORT, FILES_MANIFEST):
                continue
            p = Path(root) / name
            rel = p.relative_to(path).as_posix()
            try:
                st = p.stat()
            except OSError:
                # a dangling link or a link loop: the link stands for itself here, so that one bad
                # entry does not abort the whole run; the reader judges it if it reads it
                target = os.readlink(p) if p.is_symlink() else "unreadable"
                h.update(f"{rel}\0link\0{target}\n".encode())
                continue
            h.update(f"{rel}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


# ----------------------------------------------------------------------------
# Partition results


@dataclass
class PartResult:
    """What one partition did.  ``counts`` are summed over partitions in the report.

    ``skipped`` entries are dicts with at least ``reason``; ingest adds ``file``,
    ``frame`` and ``frames`` (how many frames the skip cost).
    """

    counts: dict[str, int] = field(default_factory=dict)
    skipped: list[dict] = field(default_factory=list)
    extra: dict = field(default_factory=dict)
    seconds: float = 0.0

    def to_json(self) -> dict:
        return {"counts": self.counts, "skipped": self.skipped, "extra": self.extra, "seconds": self.seconds}

    @classmethod
    def from_json(cls, d: dict) -> "PartResult":
        return cls(counts=d.get("counts", {}), skipped=d.get("skipped", []), extra=d.get("extra", {}),
                   seconds=d.get("seconds", 0.0))


# ----------------------------------------------------------------------------
# The stage contract


class Stage:
    """Base class of every batch stage.

    Subclasses set ``name`` (the CLI subcommand), ``version`` (bump it when the
    bytes a stage writes change) and ``PARAMS`` (user-tunable params, validated
    with defaults), and implement :meth:`partitions`, :meth:`process` and
    :meth:`finalize`.  ``config`` is what the plan passes (camera dicts, dataset
    info): JSON-able, fingerprinted, not user-validated.

    A stage object is pickled to worker processes: keep it plain data, open
    stores inside :meth:`process`, never hold open handles or rely on globals.
    """

    name: str = "stage"  # a class's; a JobOutput names itself per instance
    version: ClassVar[str] = "1"
    PARAMS: ClassVar[dict[str, Field]] = {}
    #: Frames per partition of the frame-range stages (``--partition-frames``; None = the stage's
    #: default).  Scheduling only: not in the fingerprint, the output bytes do not depend on it.
    partition_frames: int | None = None

    def __init__(self, out: Path, inputs: dict[str, Input] | None = None, params: dict | None = None,
                 config: dict | None = None, label: str | None = None):
        self.out = Path(out)
        self.inputs = dict(inputs or {})
        self.params = validate(params or {}, self.PARAMS, f"params.{self.name}", Path("."))
        self.config = dict(config or {})
        self.label = label or f"{self.name}:{self.out.name}"
        self._fp: str | None = None
        self.on_error = "fail"
        self.assembled: dict[str, Path] = {}  # set by the runner before finalize (see assembly)

    # --- to implement -------------------------------------------------------

    def partitions(self) -> list[str]:
        """Stable, sorted partition keys (an episode, a file, a block of frames)."""
        return ["all"]

    def process(self, key: str, work: Path) -> PartResult:
        """Process one partition, writing files only under ``work`` (a fresh folder)."""
        raise NotImplementedError

    def finalize(self, results: dict[str, PartResult], parts: dict[str, Path], final: Path) -> dict:
        """Assemble the finished parts into ``final`` (a fresh folder).  Returns extra report fields.
        Pieces that :meth:`assemble` encoded are in ``self.assembled`` ({key: folder}, in key order)."""
        raise NotImplementedError

    def assembly(self, results: dict[str, PartResult], parts: dict[str, Path], folder: Path) -> list[str]:
        """Optional: keys of tasks that encode pieces of the output in parallel, through the same
        executor, once every partition is done and before :meth:`finalize` (what a partition cannot
        encode itself because where its rows land is known only from all the parts: ingest).  Leave
        what the tasks need in files under ``folder`` (they run anywhere: never in this object).
        A key must change with what it would encode, so that pieces of a killed run are reused only
        when they are the same.  Default: none."""
        return []

    def assemble(self, key: str, folder: Path, work: Path) -> PartResult:
        """Encode assembly piece ``key`` into ``work`` (a fresh folder), from what :meth:`assembly` left
        in ``folder``."""
        raise NotImplementedError

    def driver_results(self, results: dict[str, PartResult], parts: dict[str, Path]) -> dict[str, PartResult]:
        """Optional: counts and skipped items of the driver's own work on the finished partitions
        (ingest: a long source's partitions cleaned together), each reported under the partition
        key it names, after that partition's own.  Called after :meth:`finalize`.  Default: none."""
        return {}

    # --- provided -----------------------------------------------------------

    def fingerprint(self) -> str:
        if self._fp is None:
            self._fp = sha256(canonical_json({
                "stage": self.name, "version": self.version, "params": self.params, "config": self.config,
                "inputs": {k: v.fingerprint() for k, v in sorted(self.inputs.items())},
            }))
        return self._fp

    @property
    def partial_dir(self) -> Path:
        return self.out.parent / f".{self.out.name}.partial-{self.fingerprint()[:16]}"

    def state_dir(self, key: str) -> Path:
        """A folder for partition ``key``'s resumable state (training checkpoints): unlike the
        ``work`` folder of :meth:`process`, it survives a killed run of the same fingerprint, and
        it goes with the rest of the partial state when the stage publishes."""
        return self.partial_dir / "state" / key

    def report(self) -> dict | None:
        return read_report(self.out)

    def owns(self, out: Path) -> bool:
        """True when ``out`` (an existing, non-empty folder, not a link) is this stage's own output, which
        :func:`check_output` lets it replace without ``overwrite``: its ``_stage.json`` names this stage."""
        rep = read_report(out)
        return rep is not None and rep.get("stage") == self.name

    def status(self) -> str:
        """'done' | 'stale' | 'partial k/n' | 'missing'."""
        rep = self.report()
        if rep is not None and rep.get("fingerprint") == self.fingerprint():
            return "done" if intact(self.out) else "damaged"
        parts = self.partial_dir / "parts"
        if parts.is_dir():
            n_done = sum(1 for p in parts.iterdir() if (p / PART_REPORT).is_file())
            return f"partial {n_done} parts"
        return "stale" if rep is not None or self.out.exists() else "missing"


def read_report(out: Path) -> dict | None:
    p = Path(out) / STAGE_REPORT
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return None


# ----------------------------------------------------------------------------
# Running


def _run_partition(stage: Stage, key: str) -> tuple[str, dict]:
    """Worker body: process one partition aside, then publish it with a rename."""
    root = stage.partial_dir
    work = root / "tmp" / f"{key}-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        result = stage.process(key, work)
    except InputError as e:
        if stage.on_error != "skip":
            shutil.rmtree(work, ignore_errors=True)
            raise
        # The whole partition is unusable; say so, with the frames it cost.
        result = PartResult(counts={"frames_in": e.frames, "frames_out": 0}, skipped=[e.as_skip()])
    except OSError as e:
        # The path is found in the failing frames, which stay in this process, and a short write's
        # cause in the disk's state before its file goes: name both on the error, so that a
        # worker's full disk reaches the user as one line with its path.
        named = named_os_error(e)
        shutil.rmtree(work, ignore_errors=True)
        if named is e:
            raise
        raise named from e
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result.seconds = time.perf_counter() - t0
    _publish_piece(work, root / "parts" / key, result)
    return key, result.to_json()


def _run_assembly(stage: Stage, key: str) -> tuple[str, dict]:
    """Worker body of an assembly piece (:meth:`Stage.assemble`): encoded aside, published by a rename
    into ``assembled/``, as a partition is into ``parts/``."""
    root = stage.partial_dir
    work = root / "tmp" / f"assembly-{key}-{uuid.uuid4().hex[:8]}"
    work.mkdir(parents=True)
    t0 = time.perf_counter()
    try:
        result = stage.assemble(key, root / "assembly", work)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    result.seconds = time.perf_counter() - t0
    _publish_piece(work, root / "assembled" / key, result)
    return key, result.to_json()


def _publish_piece(work: Path, dest: Path, result: PartResult) -> None:
    """A finished partition or assembly piece: its report into ``work``, then ``work`` renamed to
    ``dest``; if another worker finished it first (Ray retries a task), the first one stays."""
    _write_json_atomic(work / PART_REPORT, result.to_json())
    dest.parent.mkdir(parents=True, exist_ok=True)
    if dest.exists():
        shutil.rmtree(work, ignore_errors=True)
    else:
        os.rename(work, dest)


def _write_json_atomic(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + f".tmp-{uuid.uuid4().hex[:8]}")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_json_default))
    os.replace(tmp, path)


def _inside(a: Path, b: Path) -> bool:
    """True when ``a`` is ``b`` or lies inside it (both resolved; neither need exist)."""
    a, b = Path(a).resolve(), Path(b).resolve()
    return a == b or b in a.parents


def check_output(stage: Stage, overwrite: bool = False) -> None:
    """Refuse (:class:`OutputError`) an output path whose writing would destroy what the stage does not own.

    Never allowed: ``out`` equal to an input, inside one, or holding one.  Replaced
    without asking: nothing there, an empty folder, or an output whose ``_stage.json``
    says this stage (``stage.name``) wrote it.  Anything else needs ``overwrite``.
    """
    out = stage.out
    for name, inp in stage.inputs.items():
        p = Path(inp.path)
        if _inside(out, p) or _inside(p, out):
            how = ("is the input" if out.resolve() == p.resolve() else
                   "lies inside the input" if _inside(out, p) else "holds the input")
            raise OutputError(f"{stage.label}: the output {out} {how} '{name}' ({p}); writing it would "
                              "destroy that input: choose an --out outside it")
    if not out.exists() and not out.is_symlink():
        return
    if out.is_dir() and not out.is_symlink() and not any(out.iterdir()):
        return
    # A link is never this stage's own output, even to one: its target is not the runner's to replace.
    if out.is_dir() and not out.is_symlink() and stage.owns(out):
        return
    rep = read_report(out) if out.is_dir() else None
    if overwrite:
        return
    if not out.is_dir() or out.is_symlink():
        what = "not a folder"
    elif rep is not None:
        what = f"the output of another stage ({rep.get('stage')!r}, not {stage.name!r})"
    else:
        what = "a folder that is not an exaug output (no _stage.json)"
    raise OutputError(f"{stage.label}: refusing to replace {out}: it is {what}; choose another --out, or pass "
                      "--overwrite to replace it")


class JobOutput(Stage):
    """The output folder of a job that writes it itself, not through :func:`run_stage` (``exaug train``,
    ``exaug depth-train``: one long process that resumes from its own checkpoints), described so that
    :func:`claim_output` guards it with :func:`check_output`, as every stage's output is guarded.

    ``inputs``: name -> path of what the job reads; ``owns(out)``: whether the job's own files are
    in the existing folder ``out`` (it resumes there, so it is not replaced).
    """

    def __init__(self, name: str, out: Path, inputs: dict[str, Path], owns: Callable[[Path], bool]):
        super().__init__(out, {k: Input(Path(p)) for k, p in inputs.items()}, label=f"{name}:{Path(out).name}")
        self.name = name
        self._owns = owns

    def owns(self, out: Path) -> bool:
        return self._owns(out)


def claim_output(job: JobOutput, overwrite: bool = False) -> Path:
    """Check a job's output as :func:`check_output` checks a stage's (never an input, never a folder it
    does not own unless ``overwrite``); with ``overwrite``, a foreign folder is replaced (removed, a link
    itself, never its target) before the job writes.  Returns the folder."""
    check_output(job, overwrite)
    out = job.out
    if out.is_symlink() or out.is_file():
        out.unlink()
    elif out.is_dir() and any(out.iterdir()) and not job.owns(out):
        shutil.rmtree(out)
    elif out.is_dir():
        _refuse_links(out, job.label)
    return out


def _refuse_links(folder: Path, label: str) -> None:
    """An OutputError naming the first symbolic link (or other non-file, non-folder) inside a job's
    own folder: the job writes files there by name (``checkpoints/latest.pt.tmp``, ``config.json``),
    and a link planted at one would turn that write into one outside ``OUT``."""
    for root, dirs, files in os.walk(folder, followlinks=False):
        for name in sorted(dirs + files):
            p = Path(root) / name
            mode = p.lstat().st_mode
            if stat.S_ISLNK(mode):
                raise OutputError(f"{label}: {p} is a symbolic link (to {os.readlink(p)}) inside its run folder; "
                                  "exaug never writes through a link it did not make: remove the link and run again")
            if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
                raise OutputError(f"{label}: {p} is not a regular file or folder (a FIFO, a device or a socket) "
                                  "inside its run folder: remove it and run again")


def _own_dir(path: Path, label: str) -> Path:
    """``path``, a folder of the runner's own (a partial folder and what it holds), or
    :class:`OutputError` when what is there is a symbolic link or not a folder.

    The runner deletes and writes in these folders; their names are predictable, so a link
    planted at one would otherwise turn an ``rmtree`` or a write into one outside ``OUT``.
    """
    if path.is_symlink():
        raise OutputError(f"{label}: {path} is a symbolic link (to {os.readlink(path)}), where exaug keeps its "
                          "own partial work; exaug never deletes or writes through a link it did not make: "
                          "remove the link and run again")
    if path.exists() and not path.is_dir():
        raise OutputError(f"{label}: {path} is not a folder, where exaug keeps its own partial work: remove it "
                          "and run again")
    return path


def _process_state(pid: str) -> str | None:
    """The state letter of process ``pid`` on this machine (R, S, D, T stopped, t traced, Z), or
    None where it cannot be read (no such process, another machine's PID, no /proc)."""
    try:
        stat_line = Path(f"/proc/{int(pid)}/stat").read_text()
    except (OSError, ValueError):
        return None
    return stat_line.rsplit(")", 1)[-1].split()[0]


def _wait_for_lock(fd: int, holder: str, out: Path, lock: Path, label: str, stopped_grace_s: float) -> None:
    """Wait for the lock on ``fd``; an OutputError when its holder has been stopped (SIGSTOP, a
    debugger) for ``stopped_grace_s``: a stopped writer never finishes, and waiting on it would
    hang this run with no word of why."""
    stopped_since = None
    while True:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except BlockingIOError:
            pass
        state = _process_state(holder)
        if state in ("T", "t"):
            stopped_since = stopped_since or time.monotonic()
            if time.monotonic() - stopped_since >= stopped_grace_s:
                raise OutputError(f"{label}: {out} is locked by PID {holder} (lock {lock}), which is stopped "
                                  f"(state {state}) and cannot finish; resume it (kill -CONT {holder}) or end it, "
                                  "then run again")
        else:
            stopped_since = None
        time.sleep(0.2)


@contextlib.contextmanager
def output_lock(out: Path, label: str, stopped_grace_s: float = 10.0):
    """Hold the exclusive lock of output ``out`` (``.NAME.lock`` beside it); wait while another holds it,
    unless the holder is a process of this machine that stays stopped for ``stopped_grace_s``.

    The lock file is left in place: removing it would let a third writer lock a new file
    while a second still waits on the old one.  It is opened without following a link and
    must be a regular file with one name: it is truncated, and a link (symbolic or hard)
    planted at its predictable name would truncate its target.
    """
    out.parent.mkdir(parents=True, exist_ok=True)
    lock = out.parent / f".{out.name}.lock"
    try:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o644)
    except OSError as e:
        if e.errno != errno.ELOOP:
            raise
        raise OutputError(f"{label}: {lock} is a symbolic link (to {os.readlink(lock)}), not exaug's lock file; "
                          "exaug never writes through a link it did not make: remove the link and run again") from None
    st = os.fstat(fd)
    if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
        os.close(fd)
        what = "not a regular file" if not stat.S_ISREG(st.st_mode) else f"a file with {st.st_nlink} names (a hard link)"
        raise OutputError(f"{label}: {lock} is {what}, not exaug's lock file; remove it and run again")
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            print(f"{label}: {out} is being written by PID {holder} (lock {lock}); waiting for it to finish",
                  file=sys.stderr, flush=True)
            _wait_for_lock(fd, holder, out, lock, label, stopped_grace_s)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)  # releases the lock


@dataclass
class StageOutcome:
    stage: Stage
    status: str  # "ran" | "cached"
    report: dict

    @property
    def seconds(self) -> float:
        return 0.0 if self.status == "cached" else self.report.get("timings", {}).get("total_s", 0.0)


def _cached(stage: Stage) -> dict | None:
    rep = stage.report()
    if rep is not None and rep.get("fingerprint") == stage.fingerprint() and intact(stage.out):
        return rep
    return None


def run_stage(stage: Stage, executor=None, on_error: str = "fail", progress: bool = True,
              overwrite: bool = False) -> StageOutcome:
    """Run one stage to completion (or report it cached).  Its inputs must be finished.

    ``overwrite``: replace an existing output that is not this stage's (see :func:`check_output`).
    Holds the output's lock (:func:`output_lock`) while it runs.
    """
    check_output(stage, overwrite)
    rep = _cached(stage)
    if rep is not None:
        return StageOutcome(stage, "cached", rep)
    with output_lock(stage.out, stage.label):
        rep = _cached(stage)  # another writer may have finished it while this one waited
        if rep is not None:
            return StageOutcome(stage, "cached", rep)
        check_output(stage, overwrite)
        return _run_locked(stage, executor, on_error, progress)


def _run_locked(stage: Stage, executor, on_error: str, progress: bool) -> StageOutcome:
    """Run ``stage`` (its output's lock held, not cached): its partitions, its assembly pieces, then
    finalize into the partial folder's ``final/``, its report, and the publication of ``final/`` as
    ``stage.out``.  Finished partitions and pieces of a killed run of the same fingerprint are
    resumed, not run again."""
    executor = executor or SerialExecutor()
    fp = stage.fingerprint()
    _check_inputs_finished(stage)
    stage.on_error = on_error
    if getattr(executor, "partition_frames", None):
        stage.partition_frames = executor.partition_frames
    t0 = time.perf_counter()
    root = _prepare_partial_dir(stage)

    keys = stage.partitions()
    if len(set(keys)) != len(keys):
        raise StageError(f"{stage.label}: duplicate partition keys")
    results, resumed = _run_partitions(stage, executor, root, keys, progress)
    parts = {k: root / "parts" / k for k in keys}
    ordered = {k: results[k] for k in keys}
    nodes = dict(getattr(executor, "last_nodes", None) or {})

    ta = time.perf_counter()
    akeys, assembled = _run_assembly_pieces(stage, executor, root, ordered, parts, progress, nodes)
    assembly_wall = time.perf_counter() - ta

    final = root / "final"
    shutil.rmtree(final, ignore_errors=True)
    final.mkdir(parents=True)
    t1 = time.perf_counter()
    extra = stage.finalize(ordered, parts, final) or {}
    t2 = time.perf_counter()
    counts, skipped = _merged_counts(results, keys, stage.driver_results(ordered, parts))
    timings = {
        "total_s": round(time.perf_counter() - t0, 3),
        "partitions_s": round(sum(r.seconds for r in results.values()), 3),
        # parallel work after the partitions (Stage.assembly): its pieces' seconds, and its wall time
        **({"assembly_s": round(sum(r.seconds for r in assembled.values()), 3),
            "assembly_wall_s": round(assembly_wall, 3), "assembly_pieces": len(akeys)} if akeys else {}),
        "finalize_s": round(t2 - t1, 3),
    }
    report = _stage_report(stage, fp, on_error, len(keys), resumed, counts, skipped, timings, nodes, extra)
    # Every file, hashed and flushed, before the report that marks the output finished.
    report["file_manifest"] = write_manifest(final, fsync=True, reuse=True)
    # The driver's serial time after the partitions: finalize, then this manifest and the publication
    # below (the rename and the removal of the partial folder are not in it: they follow the report).
    report["timings"]["publish_s"] = round(time.perf_counter() - t2, 3)
    _write_json_atomic(final / STAGE_REPORT, report)
    _publish(stage, root, final)
    report["timings"]["total_s"] = round(time.perf_counter() - t0, 3)
    return StageOutcome(stage, "ran", report)


def _check_inputs_finished(stage: Stage) -> None:
    """StageError unless every input with a producer holds that producer's finished output (a
    report of its current fingerprint)."""
    for name, inp in stage.inputs.items():
        if inp.producer is not None:
            irep = read_report(inp.path)
            if irep is None or irep.get("fingerprint") != inp.producer.fingerprint():
                raise StageError(f"{stage.label}: input '{name}' ({inp.path}) is not finished; run its stage first")


def _prepare_partial_dir(stage: Stage) -> Path:
    """The stage's partial folder (``stage.partial_dir``), ready to run in: its own subfolders
    checked (no links planted there), other fingerprints' partial folders of the same output and
    a killed run's in-flight ``tmp/`` work removed, ``parts/`` made.  Finished parts are kept."""
    root = _own_dir(stage.partial_dir, stage.label)
    for sub in ("tmp", "parts", "final", "old", "state", "assembly", "assembled"):
        _own_dir(root / sub, stage.label)
    # Partial work of other fingerprints of the same output is obsolete (the name escaped: an
    # output named 'gs*' is not a pattern; a link there is not ours to follow).
    for other in stage.out.parent.glob(f".{glob.escape(stage.out.name)}.partial-*"):
        if other != root and not other.is_symlink():
            shutil.rmtree(other, ignore_errors=True)
    shutil.rmtree(root / "tmp", ignore_errors=True)  # in-flight work of a killed run
    (root / "parts").mkdir(parents=True, exist_ok=True)
    return root


def _finished_pieces(folder: Path, keys: list[str], label: str) -> tuple[dict[str, PartResult], list[str]]:
    """The results of the pieces (partitions or assembly pieces) of ``keys`` already published in
    ``folder`` (a ``<key>/_part.json`` there, from a killed run of this fingerprint), and the keys
    still to run, in ``keys``' order."""
    done: dict[str, PartResult] = {}
    todo = []
    for k in keys:
        pr = _own_dir(folder / k, label) / PART_REPORT
        if pr.is_file():
            done[k] = PartResult.from_json(json.loads(pr.read_text()))
        else:
            todo.append(k)
    return done, todo


def _run_partitions(stage: Stage, executor, root: Path, keys: list[str],
                    progress: bool) -> tuple[dict[str, PartResult], int]:
    """Every partition of ``keys`` not finished yet, through ``executor`` (published into
    ``root/parts/<key>``); (each key's result: the resumed ones first, then in the order they
    finished; how many were resumed)."""
    results, todo = _finished_pieces(root / "parts", keys, stage.label)
    resumed = len(results)
    bar = Progress(len(keys), stage.label, initial=resumed, enabled=progress)
    for key, res in executor.map(_run_partition, stage, todo):
        results[key] = PartResult.from_json(res)
        bar.update(1, frames=results[key].counts.get("frames_out", 0))
    bar.close()
    return results, resumed


def _run_assembly_pieces(stage: Stage, executor, root: Path, ordered: dict[str, PartResult],
                         parts: dict[str, Path], progress: bool,
                         nodes: dict[str, int]) -> tuple[list[str], dict[str, PartResult]]:
    """The stage's assembly pieces (:meth:`Stage.assembly` over the finished partitions), run in
    parallel like partitions and resumable like them (published into ``root/assembled/<key>``);
    sets ``stage.assembled`` (key -> folder) and adds the executor's per-node piece counts to
    ``nodes``.  Returns (the piece keys, each piece's result)."""
    shutil.rmtree(root / "assembly", ignore_errors=True)
    (root / "assembly").mkdir()
    akeys = stage.assembly(ordered, parts, root / "assembly")
    assembled: dict[str, PartResult] = {}
    if akeys:
        (root / "assembled").mkdir(exist_ok=True)
        for old in (root / "assembled").iterdir():
            if old.name not in akeys:
                shutil.rmtree(old, ignore_errors=True)  # another layout's (a killed run's other parts)
        assembled, atodo = _finished_pieces(root / "assembled", akeys, stage.label)
        abar = Progress(len(akeys), f"{stage.label} (assembly)", initial=len(assembled), enabled=progress)
        for key, res in executor.map(_run_assembly, stage, atodo):
            assembled[key] = PartResult.from_json(res)
            abar.update(1)
        abar.close()
        for ip, n in (getattr(executor, "last_nodes", None) or {}).items():
            nodes[ip] = nodes.get(ip, 0) + n
    stage.assembled = {k: root / "assembled" / k for k in akeys}
    return akeys, assembled


def _merged_counts(results: dict[str, PartResult], keys: list[str],
                   driver: dict[str, PartResult] | None = None) -> tuple[dict[str, int], list[dict]]:
    """The partitions' counts summed per name, and their skipped items each tagged with its
    partition, in ``keys``' (the partition) order; ``driver`` (:meth:`Stage.driver_results`) adds
    to the partition it names, after the partition's own."""
    counts: dict[str, int] = {}
    skipped: list[dict] = []
    for k in keys:
        for r in (results[k], *(() if driver is None or k not in driver else (driver[k],))):
            for ck, cv in r.counts.items():
                counts[ck] = counts.get(ck, 0) + int(cv)
            for s in r.skipped:
                skipped.append(dict(s, partition=k))
    return counts, skipped


def _stage_report(stage: Stage, fp: str, on_error: str, n_partitions: int, resumed: int, counts: dict[str, int],
                  skipped: list[dict], timings: dict, nodes: dict[str, int], extra: dict) -> dict:
    """The stage report (``_stage.json``) of a run of fingerprint ``fp``, before its file manifest
    and its ``publish_s``; ``extra`` (what finalize returned) last, so a stage may add keys."""
    return {
        "stage": stage.name,
        "label": stage.label,
        "version": stage.version,
        "fingerprint": fp,
        "params": stage.params,
        "config": stage.config,
        "inputs": {k: {"path": str(v.path), "fingerprint": v.fingerprint()} for k, v in stage.inputs.items()},
        "partitions": n_partitions,
        "resumed_partitions": resumed,
        "counts": counts,
        "skipped": skipped,
        "timings": timings,
        "on_error": on_error,
        # where this run's partitions ran, per node address (Ray), when the executor says
        **({"nodes": dict(sorted(nodes.items()))} if nodes else {}),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        **extra,
    }


def _publish(stage: Stage, root: Path, final: Path) -> None:
    """Publish ``final`` (report written) as ``stage.out``: the old output (another fingerprint's)
    moves aside into ``root/old``, the new one takes its place by a rename, then the partial
    folder ``root`` goes."""
    if stage.out.exists():
        old = root / "old"
        shutil.rmtree(old, ignore_errors=True)
        os.rename(stage.out, old)
    stage.out.parent.mkdir(parents=True, exist_ok=True)
    os.rename(final, stage.out)
    shutil.rmtree(root, ignore_errors=True)


def summary_table(outcomes: list[StageOutcome]) -> str:
    """A fixed-width table: stage, status, partitions, counts in/out, skipped, seconds."""
    rows = [("stage", "status", "parts", "in", "out", "skipped", "seconds")]
    for o in outcomes:
        c = o.report.get("counts", {})
        rows.append((
            o.stage.label, o.status, str(o.report.get("partitions", "")),
            str(c.get("frames_in", c.get("items_in", ""))), str(c.get("frames_out", c.get("items_out", ""))),
            str(len(o.report.get("skipped", []))), f"{o.seconds:.1f}",
        ))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(cell.ljust(w) for cell, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def format_warnings(outcomes: list[StageOutcome]) -> str:
    """One ``warning: [stage] ...`` line per warning a stage's report records (``warnings``: what
    ran but deserves a look, e.g. a render whose target camera barely overlaps the source's)."""
    return "\n".join(f"warning: [{o.stage.label}] {w}" for o in outcomes for w in o.report.get("warnings", []))


def format_skips(outcomes: list[StageOutcome], limit: int = 20) -> str:
    lines = []
    for o in outcomes:
        for s in o.report.get("skipped", [])[:limit]:
            where = s.get("file", s.get("partition", ""))
            frame = f" frame {s['frame']}" if s.get("frame") is not None else ""
            lines.append(f"  skipped [{o.stage.label}] {where}{frame}: {s.get('reason')}")
        extra = len(o.report.get("skipped", [])) - limit
        if extra > 0:
            lines.append(f"  ... and {extra} more in {o.stage.out / STAGE_REPORT}")
    return "\n".join(lines)


__all__ = [
    "Field", "Input", "InputError", "JobOutput", "ManifestError", "OutputError", "PartResult", "Stage", "StageError",
    "StageOutcome", "check_output", "claim_output", "output_lock", "run_stage", "summary_table", "raw_fingerprint",
    "read_report",
]
