"""``exaug run`` with slow partitions of one stage, for the node-loss test (tests/test_scale.py).

``python tests/ray_chaos.py STAGE SECONDS MARKERS RUN-ARGS...`` runs ``exaug run RUN-ARGS...`` in
this process, except that every partition of stage STAGE first leaves an empty file
``MARKERS/<key>@<node IP>@<attempt>`` and sleeps SECONDS: the test sees which node runs what, and
has the time to lose a node while its partitions are in flight.  The wrapper is defined here, in
``__main__``, so Ray's cloudpickle sends it to the workers by value.
"""

from __future__ import annotations

import sys
import time
import uuid
from pathlib import Path

from exaug.pipeline import runner

STAGE, DELAY, MARKERS = sys.argv[1], float(sys.argv[2]), sys.argv[3]
_publish = runner._run_partition


def slow(stage, key):
    if stage.name == STAGE:
        import ray

        Path(MARKERS, f"{key}@{ray.util.get_node_ip_address()}@{uuid.uuid4().hex[:8]}").touch()
        time.sleep(DELAY)
    return _publish(stage, key)


if __name__ == "__main__":
    runner._run_partition = slow  # the runner looks it up when it maps a stage's partitions
    from exaug.cli import main

    sys.argv = ["exaug", *sys.argv[4:]]
    main()
