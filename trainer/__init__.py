"""The trainer: a separate consumer of shard stores.

It reads the pipeline's outputs only through the shard reader (``exaug.pipeline.stores``:
``ShardStore``, the layout and attributes of ``exaug.shard/1``) and imports no stage, no run
manifest and no run layout: it is handed shard paths (``exaug train RUN_MANIFEST`` resolves one
in the app layer, :mod:`exaug.commands`).  From the rest of ``exaug.pipeline`` it uses the shared
utilities only: the error types (``errors``), the typed config validator, YAML reader and
ManifestError (``manifests``), the CLI wrapper (``cliutil``), the progress line (``progress``),
the weights-only checkpoint loader (``checkpoints``), the output claim (``runner.claim_output``),
the device reading (``devices``), planar motion (``planar``), image quality (``image_quality``)
and the ground truth's lookup (``truth``).  ``tests/test_imports.py`` holds it.

Modules: ``dataset`` (ShardDataset, collate), ``policy`` (pi_theta), ``loading`` (a run folder's
policy: the interface evaluation and the navigator load policies through), ``variants`` (the
variants' names), ``objective`` (J and its terms), ``train`` (``train(config) -> run_dir``),
``evaluate`` (``evaluate(config) -> dict``, ``exaug evaluate``: config and orchestration),
``metrics`` (PGA, PCF, PTA, J of one method), ``scene`` (true world meshes and their spatial
index), ``conditioning`` (the r_s / w_l sweep), ``tables`` (markdown), ``plots`` (bird's-eye
views), ``bench`` (``bench() -> dict`` for ``make bench``), ``synthetic`` (small shard stores for
the bench and the tests).  Imported lazily: ``import exaug.trainer`` costs nothing.
"""
