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
    """``small_disk(size, fs="tmpfs")``: a new empty folder on a file system of ``size`` (e.g. "1m")
    that fills up for real (ENOSPC from the kernel, not a patched function): a tmpfs, or an ext4
    image on a loop device (delayed allocation: where a sparse memory map dies of SIGBUS).  Skips
    where this process may not mount (not root, no CAP_SYS_ADMIN, no loop device, no
    ``mount`` / ``mkfs.ext4``); unmounted after the test."""
    import subprocess

    mounted = []

    def make(size: str, fs: str = "tmpfs"):
        d = tmp_path / f"disk{len(mounted)}"
        d.mkdir()
        if fs == "tmpfs":
            steps = [["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(d)]]
        else:
            img = tmp_path / f"disk{len(mounted)}.img"
            steps = [["truncate", "-s", size.upper(), str(img)], ["mkfs.ext4", "-q", str(img)],
                     ["mount", "-o", "loop", str(img), str(d)]]
        for cmd in steps:
            try:
                r = subprocess.run(cmd, capture_output=True, text=True, timeout=60)
            except (OSError, subprocess.SubprocessError) as e:
                pytest.skip(f"cannot make a small {fs} here ({e})")
            if r.returncode:
                pytest.skip(f"cannot make a small {fs} here ({cmd[0]}: {r.stderr.strip() or r.returncode})")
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
