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
