"""Shared fixtures."""

from __future__ import annotations

import os

import pytest


@pytest.fixture
def render_kernel():
    """The compiled render kernel.  Its build failing is a test failure with the compiler's message
    (a machine with gcc that cannot build it would render other bytes than it should); only
    EXAUG_SPLAT_KERNEL=0, the explicit torch-only setting, skips."""
    from exaug.pipeline import splat_kernel

    if os.environ.get("EXAUG_SPLAT_KERNEL", "1") == "0":
        pytest.skip("EXAUG_SPLAT_KERNEL=0: the torch path only")
    try:
        return splat_kernel.library()
    except splat_kernel.KernelBuildError as e:
        pytest.fail(f"the render kernel did not build:\n{e}")


@pytest.fixture
def small_disk(tmp_path):
    """``small_disk(size)``: a new empty folder on a tmpfs of ``size`` (e.g. "1m"), a real disk that
    fills up (ENOSPC from the kernel, not a patched function).  Skips where this process may not
    mount (not root, no CAP_SYS_ADMIN, no ``mount``); unmounted after the test."""
    import subprocess

    mounted = []

    def make(size: str):
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        try:
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)],
                               capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.SubprocessError) as e:
            pytest.skip(f"cannot mount a small tmpfs here ({e})")
        if r.returncode:
            pytest.skip(f"cannot mount a small tmpfs here ({r.stderr.strip() or r.returncode})")
        mounted.append(d)
        return d

    yield make
    for d in reversed(mounted):
        subprocess.run(["umount", "-l", str(d)], capture_output=True, timeout=30)


def file_size_limit(limit: int):
    """A ``preexec_fn`` that caps the size of every file the child (and its workers) writes at
    ``limit`` bytes (RLIMIT_FSIZE: a write past it fails with EFBIG; Python ignores SIGXFSZ), a
    limit the kernel enforces that needs no privileges."""
    import resource

    def apply():
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))

    return apply
