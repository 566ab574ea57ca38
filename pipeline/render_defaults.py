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
#: Back-projection's incidence limit [deg]: rays further off their lens's axis give no point.  A
#: z-depth d at incidence theta is the range d / cos(theta): near 90 deg a depth value resampled
#: from a neighbouring pixel (the working-size images are resized from the raw frames) lands the
#: point far from where it was; seen on the 183-deg GS lens as points inside the robot's own body.
#: At 80 deg the range amplifies z-depth errors 5.8x; beyond, clouds were unusable.  Unlike the
#: numbers above it is not in a stage's params unless a run sets ``max_incidence_deg``
#: (``depth_inputs.drop_unset``): changing it here must bump the clouds and render stages' versions.
MAX_INCIDENCE_DEG = 80.0
#: cos(MAX_INCIDENCE_DEG), the literal the render kernel is handed (splat_kernel.c's exaug_rays).
COS_MAX_INCIDENCE = float.fromhex("0x1.63a1a7e0b738cp-3")
