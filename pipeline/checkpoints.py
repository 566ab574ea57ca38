"""Reading PyTorch files (depth and policy checkpoints, official weights) without running code,
and writing them so that a full disk is an OSError naming the file.

``torch.load`` unpickles; with ``weights_only=False`` a checkpoint can run any code while it is
read.  Every load in exaug goes through :func:`load_torch`, which uses ``weights_only=True``:
tensors, plain containers (dict, list, tuple, OrderedDict) and numbers/strings only.  A file that
needs anything more is refused with one line naming the file and the global it asked for.
"""

from __future__ import annotations

import io
import os
import pickle
import re
from pathlib import Path

from exaug.pipeline.errors import StageError


def _first_line(e: BaseException) -> str:
    text = str(e).strip()
    return text.splitlines()[0] if text else type(e).__name__


def _torch_reason(e: BaseException) -> str:
    """The informative line of torch's weights-only error (e.g. 'Unsupported operand 103')."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    for ln in lines:
        if ln.startswith("Unsupported") or "Error" in ln.split(":")[0]:
            return ln
    return lines[0] if lines else type(e).__name__


def load_torch(path: str | Path, map_location="cpu", what: str = "checkpoint", error: type = StageError):
    """``torch.load(path, weights_only=True)``; any failure raises ``error`` (a StageError) in one line."""
    import torch  # lazy: loads torch

    try:
        return torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        # torch's message is a page long; the refused global is what the user needs.
        m = re.search(r"Unsupported global: GLOBAL ([\w.]+)", str(e))
        if m is None:  # not a refused global: a damaged or foreign file
            raise error(f"{path}: cannot read the {what} (a PyTorch file): {_torch_reason(e)}") from None
        raise error(f"{path}: refusing to load the {what}: it needs the global {m.group(1)}, more than "
                    "tensors, plain containers and numbers, and could run code when unpickled") from None
    except Exception as e:  # noqa: BLE001 - torch raises many kinds for a damaged file
        raise error(f"{path}: cannot read the {what} (a PyTorch file): {_first_line(e)}") from None


def save_torch(obj, path: str | Path) -> None:
    """``torch.save(obj, path)``, serialised in memory first and then written as plain bytes.

    torch's own file writer reports a full disk as ``RuntimeError: [enforce fail at
    inline_container.cc] unexpected pos``; written this way it is the OSError (ENOSPC) that every
    command reports in one line naming ``path``.  Checkpoints are tens of MB: memory is not the
    limit."""
    import torch  # lazy: loads torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    try:  # never through a link planted at the name (O_NOFOLLOW: ELOOP naming it)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC | os.O_NOFOLLOW, 0o644)
        with open(fd, "wb") as fh:
            fh.write(buf.getbuffer())
    except OSError as e:
        raise OSError(e.errno, e.strerror, str(path)) from None
