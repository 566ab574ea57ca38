"""The ``exaug`` command: a click group with one subcommand per stage, plus ``run`` and ``status``.

Subcommands live next to the code they drive and are imported only when used, so
``exaug --help`` is fast and one stage's heavy imports (torch, open3d) do not slow
the others.  To add one: write a click command in its module and list it in
``COMMANDS`` below.
"""

from __future__ import annotations

import importlib
import importlib.util

import click

#: subcommand -> "module:attribute" of its click command.
COMMANDS = {
    "run": "exaug.app:run_cmd",
    "status": "exaug.app:status_cmd",
    "verify": "exaug.pipeline.integrity:verify_cmd",
    "synth": "exaug.stages.synth:synth_cmd",
    "ingest": "exaug.stages.ingest:ingest_cmd",
    "depth-train": "exaug.stages.depth_train:depth_train_cmd",
    "depth": "exaug.stages.depth:depth_cmd",
    "render": "exaug.commands:render_cmd",
    "inspect": "exaug.stages.inspect:inspect_cmd",
    "export": "exaug.stages.export:export_cmd",
    "train": "exaug.commands:train_cmd",
    "dvmpc-train": "exaug.trainer.dvmpc.train:dvmpc_train_cmd",
    "evaluate": "exaug.commands:evaluate_cmd",
    "navigate": "exaug.stages.navigate:navigate_cmd",
    "results": "exaug.results:results_cmd",
    "scale": "exaug.scale:scale_cmd",
}


class LazyGroup(click.Group):
    def list_commands(self, ctx):
        return [name for name in COMMANDS if self._spec_available(name)]

    @staticmethod
    def _spec_available(name: str) -> bool:
        module = COMMANDS[name].split(":")[0]
        return importlib.util.find_spec(module) is not None

    def get_command(self, ctx, name):
        if name not in COMMANDS or not self._spec_available(name):
            return None
        module, attr = COMMANDS[name].split(":")
        return getattr(importlib.import_module(module), attr)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="exaug")
def main():
    """exaug: geometric experience augmentation for robot navigation datasets.

    \b
    Stages (each also runs inside `exaug run RUN_MANIFEST`):
      synth -> ingest -> depth -> render (per target camera) -> train / evaluate
    """
    from exaug.pipeline.machine import keep_freed_memory  # lazy: loads numpy

    keep_freed_memory()  # torch's fresh buffers per operator, kept rather than faulted in again
