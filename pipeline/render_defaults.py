"""The view-synthesis defaults, one number each (DESIGN.md: one owner per fact).

The render stage's params (``stages.render.RENDER_PARAMS``, ``depth_inputs.BACKPROJECT_PARAMS``)
take them as their defaults, and so do the functions under the stage (``splat``, ``viewsynth``,
``backproject``, the C kernel's wrappers in ``splat_kernel``).  A render param's value is part
of a shard's fingerprint: changing a default here rebuilds every shard rendered with it.
"""

from __future__ import annotations

#: Hole filling (splat.fill_holes): how far [px] a blank pixel looks for a filled one, and how
#: many of its directions must find one.
MAX_FILL_DISTANCE = 8
FILL_MIN_NEIGHBOURS = 2
#: The paper variant's see-through test (splat step 2b): a pixel enclosed within this radius [px]
#: by a surface nearer by this fraction of its depth is blanked; radius 0 turns it off.
VISIBILITY_RADIUS = 3
VISIBILITY_TOL = 0.2
#: The flying-pixel test of back-projection (backproject.flying_pixels): a depth jump larger than
#: this fraction of the pixel's own depth to one neighbour, this many times the jump on its
#: other side.
FLYING_REL_JUMP = 0.05
FLYING_RATIO = 3.0
