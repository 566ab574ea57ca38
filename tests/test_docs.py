"""The README is a manual, and what it tells a user to type exists.

Every ``exaug <command> --option`` written in README.md and docs/*.md (inline code and code blocks)
names a real subcommand and its real options; every ``make <target>`` is a Makefile target; every
``python -m <module>`` is a module; the documents carry no history wording ("this round", "last
round"): history lives in the commit messages.  The README stays a manual: under 450 lines.
"""

import importlib.util
import re
from pathlib import Path

import click
import pytest

from exaug.cli import COMMANDS, main

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def code_spans(text: str) -> list[str]:
    """The code of a markdown text: fenced blocks (one item per line) and inline spans."""
    out = []
    fenced = re.compile(r"^```[^\n]*\n(.*?)^```", re.S | re.M)
    for block in fenced.findall(text):
        lines = block.replace("\\\n", " ").splitlines()
        out += [ln.split(" #")[0] for ln in lines]
    out += [s.replace("\n", " ") for s in re.findall(r"`([^`]+)`", fenced.sub("", text))]
    return out


def exaug_invocations(text: str) -> list[tuple[str, list[str]]]:
    """(subcommand, --options) of every ``exaug <subcommand> ...`` in the code of ``text``."""
    calls = []
    for code in code_spans(text):
        for m in re.finditer(r"(?:^|[\s(])exaug ([a-z][a-z-]*)((?: +[^|;]*)?)", code):
            calls.append((m.group(1), re.findall(r"(--[a-z][a-z0-9-]*)", m.group(2))))
    return calls


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_exaug_command_and_option_in_the_docs_exists(doc):
    calls = exaug_invocations(doc.read_text())
    bad = []
    for name, opts in calls:
        if name not in COMMANDS:
            bad.append(f"exaug {name}: no such command")
            continue
        cmd = main.get_command(click.Context(main), name)
        known = {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}
        bad += [f"exaug {name} {o}: no such option" for o in opts if o not in known]
    assert not bad, f"{doc.name}:\n" + "\n".join(sorted(set(bad)))


def test_the_readme_names_its_commands():
    calls = {name for name, _ in exaug_invocations((REPO / "README.md").read_text())}
    assert {"run", "status", "ingest", "depth", "render", "export", "train", "navigate"} <= calls


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_every_make_target_and_python_module_in_the_docs_exists(doc):
    targets = set(re.findall(r"^([a-z][a-z-]*):", (REPO / "Makefile").read_text(), re.M))
    text = "\n".join(code_spans(doc.read_text()))
    named = set(re.findall(r"\bmake ([a-z][a-z-]*)", text))
    assert named <= targets, f"{doc.name}: no such make target: {sorted(named - targets)}"
    modules = set(re.findall(r"python -m (exaug[a-z_.]*)", text))
    missing = sorted(m for m in modules if importlib.util.find_spec(m) is None)
    assert not missing, f"{doc.name}: no such module: {missing}"


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_no_history_wording_in_the_docs(doc):
    hits = re.findall(r"[^.\n]*\b(?:this|last|next|previous) round\b[^.\n]*|[^.\n]*\brounds ago\b[^.\n]*",
                      doc.read_text(), re.I)
    assert not hits, f"{doc.name}: history belongs in commit messages: {hits}"


def test_the_readme_is_a_manual_not_a_notebook():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) < 450, (f"README.md has {len(lines)} lines: measurements go to docs/figures.md "
                              "(make bench) or docs/evidence.md, design notes to docs/design.md")
    text = "\n".join(lines)
    for section in ("## Two commands", "## Data flow", "## Using real data", "## Exports for external trainers",
                    "## Scaling out", "## The closed loop", "## Failure behaviour", "## Evidence and figures",
                    "## Dependencies"):
        assert section in text, section
    assert "make test" in text  # .ci/run runs the README's test command
