"""Imports run one way (DESIGN.md, Layout), read from the source by its syntax tree, every import
counted, the ones inside functions too:

    exaug (cli, app, commands, results, ...)     -> anything below
      experiments                                -> stages and below
        stages                                   -> evaluation, navigation, sim, trainer, depthnet, synth, pipeline
          evaluation (the closed-loop harness)   -> navigation, sim, trainer, synth, pipeline
            navigation                           -> pipeline, and of the trainer only trainer.loading
            sim                                  -> synth, pipeline
            trainer                              -> pipeline (not the run layout, not run manifests)
            depthnet, synth                      -> pipeline
              pipeline                           -> pipeline

Inside ``stages``, a stage module (one that defines a Stage) imports no other stage module, and
neither does a helper a stage module imports (format readers, ingest_common, contact_sheet, ...).
No module is part of an import cycle.  KNOWN_CROSSINGS lists stage-to-stage imports still
tolerated; the test fails once one of them is gone, so the list can only shrink (it is empty since
the experiments layer, issue 24 item 1, took the paper's planner out of stages/).
"""

from __future__ import annotations

import ast
from pathlib import Path

import tomllib

REPO = Path(__file__).resolve().parents[1]
PACKAGE_DIR = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]

#: exaug.<package> -> the packages it may import (besides itself).
BELOW = {
    "pipeline": set(),
    "synth": {"pipeline"},
    "depthnet": {"pipeline"},
    "trainer": {"pipeline"},
    "sim": {"pipeline", "synth"},
    "navigation": {"pipeline", "trainer"},  # trainer: only its policy-loading interface (below)
    "evaluation": {"pipeline", "synth", "sim", "navigation", "trainer"},
    "stages": {"pipeline", "synth", "depthnet", "trainer", "sim", "navigation", "evaluation"},
    "experiments": {"pipeline", "synth", "depthnet", "trainer", "sim", "navigation", "evaluation", "stages"},
    "manifests": set(),
}
#: What navigation may import of the trainer: the policy-loading interface, not its training code.
NAVIGATION_TRAINER = {"exaug.trainer.loading"}
#: What the trainer must not import of the pipeline: the run layout and the run manifest.
TRAINER_FORBIDDEN_MODULES = {"exaug.pipeline.layout", "exaug.pipeline.executors"}
TRAINER_FORBIDDEN_NAMES = {("exaug.pipeline.manifests", "load_run"), ("exaug.pipeline.manifests", "RunManifest")}

#: Stage-to-stage imports still to be taken out of stages/ (none: the paper's planner and
#: closed-loop planning, which import the stages they plan, live in experiments/).
KNOWN_CROSSINGS: set[tuple[str, str]] = set()


def module_files() -> dict[str, Path]:
    """exaug.<dotted name> -> source file, for every module of the installed tree."""
    out = {}
    for pkg, folder in PACKAGE_DIR.items():
        for f in sorted((REPO / folder).rglob("*.py")):
            if "__pycache__" in f.parts:
                continue
            rel = f.relative_to(REPO / folder).with_suffix("").parts
            name = ".".join((pkg, *rel))
            out[name.removesuffix(".__init__")] = f
    return out


MODULES = module_files()


def imports(name: str, path: Path) -> list[tuple[str, str | None, int]]:
    """(imported module, imported name or None, line) of every exaug import in ``path``.  ``from
    exaug.x import y`` counts as an import of ``exaug.x.y`` where that is a module (a package's
    submodule, not its __init__), else of ``exaug.x``."""
    tree = ast.parse(path.read_text(), str(path))
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out += [(a.name, None, node.lineno) for a in node.names if a.name.startswith("exaug")]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if not mod.startswith("exaug"):
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.append((sub, None, node.lineno) if sub in MODULES else (mod, a.name, node.lineno))
    return out


GRAPH = {m: imports(m, f) for m, f in MODULES.items()}


def package(module: str) -> str:
    """The layer of a module: its exaug.<package>, or "exaug" for the top-level modules."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 and parts[1] in BELOW else "exaug"


def violations(graph: dict[str, list[tuple[str, str | None, int]]]) -> list[str]:
    """One line per import of ``graph`` against the layers (module docstring)."""
    bad = []
    for mod, edges in graph.items():
        src = package(mod)
        if src == "exaug":
            continue  # the commands and the app may import anything
        for target, name, line in edges:
            dst = package(target)
            where = f"{mod}:{line}"
            if dst != src and dst not in BELOW[src]:
                bad.append(f"{where}: {mod} ({src}) imports {target} ({dst})")
            if src == "navigation" and dst == "trainer" and target not in NAVIGATION_TRAINER:
                bad.append(f"{where}: navigation imports {target}; policies load through {sorted(NAVIGATION_TRAINER)}")
            if src == "trainer" and (target in TRAINER_FORBIDDEN_MODULES or (target, name) in TRAINER_FORBIDDEN_NAMES):
                bad.append(f"{where}: the trainer imports {target}{'.' + name if name else ''}: it is handed shard "
                           "paths, never a run manifest or the run layout")
    return list(dict.fromkeys(bad))  # one line per import statement


def test_no_module_imports_a_layer_above_or_beside_its_own():
    bad = violations(GRAPH)
    assert not bad, "imports against the layers:\n" + "\n".join(bad)


def test_the_layer_check_names_each_kind_of_crossing():
    """The check's own oracle: an upward, a sideways and a forbidden import are each reported."""
    fake = {
        "exaug.trainer.x": [("exaug.stages.fidelity", "psnr", 1), ("exaug.pipeline.manifests", "load_run", 2),
                            ("exaug.pipeline.stores", "ShardStore", 3)],
        "exaug.navigation.x": [("exaug.trainer.train", "load_policy", 4), ("exaug.trainer.loading", None, 5)],
        "exaug.sim.x": [("exaug.navigation.topomap", "TopoMap", 6)],
        "exaug.app": [("exaug.stages.render", None, 7)],
    }
    bad = violations(fake)
    assert [b.split(":")[1] for b in bad] == ["1", "2", "4", "6"], bad


def _defines_stage(path: Path) -> bool:
    tree = ast.parse(path.read_text())
    return any(isinstance(n, ast.ClassDef) and any(
        (isinstance(b, ast.Name) and b.id.endswith("Stage")) or (isinstance(b, ast.Attribute) and b.attr.endswith("Stage"))
        for b in n.bases) for n in tree.body)


def test_stage_modules_import_no_other_stage_module():
    stages = {m for m, f in MODULES.items() if package(m) == "stages" and _defines_stage(f)}
    helpers = {t for m in stages for t, _n, _l in GRAPH[m] if package(t) == "stages" and t not in stages}
    crossings = {(m, t) for m in stages | helpers for t, _n, _l in GRAPH[m] if t in stages and t != m}
    unknown = sorted(crossings - KNOWN_CROSSINGS)
    assert not unknown, ("a stage module (or a helper of one) imports another stage module: move the shared "
                         f"piece down a layer: {unknown}")
    gone = sorted(KNOWN_CROSSINGS - crossings)
    assert not gone, f"no longer imported: take them off KNOWN_CROSSINGS: {gone}"


def test_no_import_cycles():
    """Tarjan's strongly connected components of the module graph: every one is a single module
    (a package's __init__ importing its submodules is no cycle while they do not import it)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    sccs = []

    def visit(v: str) -> None:  # recursive: the graph is a few hundred modules deep at most
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in {t for t, _n, _l in GRAPH[v] if t in GRAPH and t != v}:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                sccs.append(sorted(comp))

    for v in sorted(GRAPH):
        if v not in index:
            visit(v)
    known = {m for edge in KNOWN_CROSSINGS for m in edge}
    unknown = [c for c in sccs if not set(c) <= known]
    assert not unknown, f"import cycles: {unknown}"


def test_the_import_reader_sees_imports_inside_functions_and_of_submodules():
    """The reader's oracle: TrainStage imports the trainer inside a function; ``from exaug.stages import
    ingest_gnm`` imports the submodule, not the package's __init__."""
    assert "exaug.trainer.train" in {t for t, _n, _l in GRAPH["exaug.stages.train"]}
    assert "exaug.trainer.loading" in {t for t, _n, _l in GRAPH["exaug.navigation.trained_policy"]}
    assert "exaug.stages.ingest_gnm" in {t for t, _n, _l in GRAPH["exaug.stages.ingest_gs"]}


def unexplained_local_imports(path: Path) -> list[int]:
    """Lines of ``path``'s imports inside functions whose run of consecutive imports carries no
    comment (on one of its lines or the line above) saying why it is not at the top."""
    src = path.read_text().splitlines()
    out = []
    for fn in ast.walk(ast.parse("\n".join(src))):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for holder in ast.walk(fn):
            body = getattr(holder, "body", None)
            if not isinstance(body, list):
                continue
            run: list[ast.stmt] = []
            for st in [*body, None]:
                if isinstance(st, (ast.Import, ast.ImportFrom)):
                    run.append(st)
                    continue
                if run and not any("#" in line for line in src[run[0].lineno - 2:run[-1].end_lineno]):
                    out.append(run[0].lineno)
                run = []
    return sorted(set(out))


def test_an_import_inside_a_function_says_why():
    """Imports sit at the top of a module; one inside a function is there to keep a heavy library
    (torch, zarr, open3d, cv2, ray, an optional extra) out of start-up, and says so."""
    bad = [f"{f.relative_to(REPO)}:{n}" for f in MODULES.values() for n in unexplained_local_imports(f)]
    assert not bad, "imports inside functions without a comment saying why: " + ", ".join(bad)
