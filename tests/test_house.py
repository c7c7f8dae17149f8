"""The house rules, held by a test: no import cycle, no import against the group order, every module's
docstring naming its one job in its first line, no shared array type defined twice, and docs/architecture.md
names every module (and no module that is gone). Cohesion, not a line count, decides where a module
splits: the line ceiling is a smell alarm far above any module's size, not the rule. The counts come
from docs/house_counts.py, the command docs/architecture.md gives."""

from __future__ import annotations

import importlib.util
from pathlib import Path
import re

REPO = Path(__file__).resolve().parents[1]
SMELL_LINES = 600


def _house_counts():
    spec = importlib.util.spec_from_file_location("house_counts", REPO / "docs" / "house_counts.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_imports_have_no_cycle_and_go_one_way():
    counts = _house_counts().counts(REPO)
    assert counts["import_cycles"] == []
    assert counts["imports_against_the_arrows"] == []


def test_every_module_names_its_job_and_none_is_a_smell_of_size():
    import ast

    house = _house_counts()
    no_job = []
    for path in house.project_files(REPO).values():
        doc = ast.get_docstring(ast.parse(Path(path).read_text()))
        if not doc or len(doc.splitlines()[0].split()) < 3:
            no_job.append(str(Path(path).relative_to(REPO)))
    assert no_job == []  # a module's first docstring line says what its one job is
    counts = house.counts(REPO)
    assert [m for m, n in counts["largest_modules"] if n > SMELL_LINES] == []


def test_no_array_type_is_defined_twice():
    counts = _house_counts().counts(REPO)
    assert counts["array_types_defined_twice"] == []


def test_the_architecture_page_names_every_module():
    house = _house_counts()
    page = (REPO / "docs" / "architecture.md").read_text()
    files = [str(p.relative_to(REPO)) for p in house.project_files(REPO).values()]
    assert [f for f in files if f"`{f}`" not in page] == []
    named = re.findall(r"^\| `((?:safe_jax|openpi_hooks|libero_runner)/[^`]+\.py)` \|", page, re.M)
    assert [f for f in named if f not in files] == []  # no row for a module that is gone
