"""The paper's experiments above the stages (issue 24, item 1): the planner that turns a run
manifest's ``experiments`` section into stages (:mod:`.planner`), the named closed loops
(:mod:`.closed_loops`).  Imports run app -> experiments -> stages -> ... -> pipeline
(tests/test_imports.py); this init imports nothing, so no module's import cycles through it.
"""
