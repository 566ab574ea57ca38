"""What every CLI command shares: error handling with exit codes, common options.

Exit codes: 0 ok, 1 bad input data or a stage that cannot run, 2 a bad manifest,
bad command-line usage, or an output path that would destroy what is not its own.  A user never sees a traceback for either; set
EXAUG_DEBUG=1 to get one.
"""

from __future__ import annotations

import errno
import functools
import os
import sys
import traceback

import click

from exaug.pipeline.errors import InputError, OutputError, StageError, named_os_error
from exaug.pipeline.executors import configure
from exaug.pipeline.manifests import ManifestError


def handle_errors(fn):
    """Decorator for click commands: known errors become one line on stderr and an exit code."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except ManifestError as e:
            _debug()
            click.echo(f"error: bad manifest: {e}", err=True)
            sys.exit(2)
        except InputError as e:
            _debug()
            click.echo(f"error: bad input: {e}", err=True)
            click.echo("  (use --on-error skip to drop bad frames or episodes and record them)", err=True)
            sys.exit(1)
        except OutputError as e:  # before StageError, its base: a usage error, exit 2
            _debug()
            click.echo(f"error: {e}", err=True)
            sys.exit(2)
        except StageError as e:
            _debug()
            click.echo(f"error: {e}", err=True)
            sys.exit(1)
        except OSError as e:
            # The system refused a read or write (disk full, read-only, permissions).  The runner
            # publishes an output only when it is complete, so nothing half-written is visible.
            _debug()
            click.echo(f"error: {os_error_line(e)}", err=True)
            sys.exit(1)

    return wrapper


def os_error_line(e: OSError) -> str:
    """One line for an OSError: the path (from the error, else from the frame that failed) and why."""
    e = named_os_error(e)
    path = e.filename
    where = f"{path}: " if path is not None else ""
    why = e.strerror or str(e) or type(e).__name__
    hint = ""
    if e.errno in (errno.ENOSPC, errno.EDQUOT):
        hint = " (the disk is full: free space and run again; the unfinished output was not published)"
    elif e.errno == errno.EFBIG:
        hint = " (over the file size limit, ulimit -f; the unfinished output was not published)"
    elif e.errno == errno.EROFS:
        hint = " (a read-only file system: choose another --out)"
    return f"{where}{why}{hint}"


def _debug():
    if os.environ.get("EXAUG_DEBUG"):
        traceback.print_exc()


def workers_option(fn):
    """``--workers N`` and where the partitions run: ``--executor process|ray``, ``--address
    auto|HOST:PORT`` (a Ray cluster to join) and ``--partition-frames N`` (frames per partition of
    depth, clouds and render, and of a long ingest source).  The command receives ``workers``; the rest configures
    :func:`exaug.pipeline.executors.make_executor` for this process."""

    @functools.wraps(fn)
    def wrapper(*args, executor, address, partition_frames, **kwargs):
        if address and executor != "ray":
            raise click.UsageError("--address is the Ray cluster to join: it needs --executor ray")
        configure(executor, address, partition_frames)
        return fn(*args, **kwargs)

    opts = [
        click.option("--workers", type=int, default=1, show_default=True,
                     help="Partitions processed in parallel (process pool; with Ray: the local Ray's CPUs)."),
        click.option("--executor", type=click.Choice(["process", "ray"]), default="process", show_default=True,
                     help="Where partitions run: a local process pool, or Ray tasks (pip install 'exaug[ray]')."),
        click.option("--address", default=None,
                     help="With --executor ray: the cluster to join, 'auto' or HOST:PORT (default: a local Ray)."),
        click.option("--partition-frames", type=click.IntRange(min=1), default=None,
                     help="Frames per partition of depth, clouds and render (default: their zarr shard size) and of "
                          "a long ingest source (default 1024); "
                          "the output bytes do not depend on it."),
    ]
    for opt in reversed(opts):
        wrapper = opt(wrapper)
    return wrapper


overwrite_option = click.option("--overwrite", is_flag=True,
                                 help="Replace an existing output that is not this stage's own (a folder without "
                                      "exaug's _stage.json of this stage); never an input.")
on_error_option = click.option("--on-error", type=click.Choice(["fail", "skip"]), default="fail",
                               show_default=True,
                               help="fail: stop at the first bad input; skip: drop it and record why.")
