"""The trainer's variants: the one list every reader of a variant name imports (the train config's
schema, the experiment and closed-loop manifests, the tables).  Cheap to import: no torch.

* ``full``: J with the paper's weights;
* ``no-geo``: w_g = 0 (J_geo still logged): the paper's "ExAug wo geo. loss";
* ``no-aug``: the full objective on shards rendered with each dataset's *source* camera (the
  config's shards say which; the trainer records the label): "ExAug wo data aug.";
* ``imitation``: the baseline trained by l2 on the recorded velocities (no traversability head).
"""

VARIANTS = ("full", "no-geo", "no-aug", "imitation")
