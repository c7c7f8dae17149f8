"""The house's counts, from a checkout's root: ``python docs/house_counts.py [--json]``
(``--missing-module-rows``: architecture.md's table rows for the modules it does not name yet).

Import cycles and imports against the arrows (every ``import`` of the three packages, at module
level or inside a function, is an edge to the project module it names), the largest modules,
function-level imports, array types defined more than once, README lines, and the files each change
scenario touches: a new model kind (:func:`model_kind_files`), a new flag rule (:func:`flag_rule_files`) and
a new baseline row (:func:`baseline_row_files`). The order the arrows follow is
:data:`ORDER`; ``tests/test_house.py`` holds the rules to it.
"""

from __future__ import annotations

import ast
from collections import Counter
import json
from pathlib import Path
import subprocess
import sys

PACKAGES = ("safe_jax", "openpi_hooks", "libero_runner")
# lowest first: a module may import its own group and any group before it
ORDER = ("safe_jax", "safe_jax.shared", "safe_jax.rollouts", "safe_jax.method", "safe_jax.evaluation",
         "safe_jax.baselines", "safe_jax.reports", "safe_jax.commands", "openpi_hooks", "openpi_hooks.commands",
         "openpi_hooks.models", "openpi_hooks.small_models", "openpi_hooks.serving", "libero_runner",
         "libero_runner.commands", "libero_runner.sim", "libero_runner.collection", "libero_runner.organism")
ARRAY_KINDS = {"Float", "Int", "Bool", "Shaped", "Num", "Integer", "UInt"}
MODEL_KINDS = ("pi0", "pi05", "pi0_fast")  # openpi's ModelType values: the names a kind-specific choice spells


def project_files(root: Path) -> dict[str, Path]:
    """Module name → file, for the tracked .py files of the three packages."""
    out = subprocess.check_output(["git", "ls-files", *(f"{p}/*.py" for p in PACKAGES)], cwd=root, text=True)
    return {f[:-3].replace("/", ".").removesuffix(".__init__"): root / f for f in out.split()}


def import_graph(mods: dict[str, Path]) -> tuple[dict[str, set[str]], list[tuple[str, int]]]:
    """The edges module → project module, and the (module, line) of every function-level import."""
    def target(name: str) -> str | None:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {m: set() for m in mods}
    nested: list[tuple[str, int]] = []
    for m, path in mods.items():
        tree = ast.parse(path.read_text())
        for fn in ast.walk(tree):
            if isinstance(fn, ast.FunctionDef | ast.AsyncFunctionDef):
                nested += [(m, n.lineno) for n in ast.walk(fn) if isinstance(n, ast.Import | ast.ImportFrom)]
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [f"{node.module}.{a.name}" for a in node.names]
            else:
                continue
            graph[m] |= {t for t in map(target, names) if t and t != m and not m.startswith(t + ".")}
    return graph, sorted(set(nested))


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in graph:
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            v, edges = work[-1]
            w = next(edges, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                component = []
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    component.append(w)
                    if w == v:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def rank(module: str) -> int:
    return max(i for i, group in enumerate(ORDER) if module == group or module.startswith(group + "."))


def array_type_definitions(mods: dict[str, Path]) -> Counter:
    """How many modules define each module-level jaxtyping alias (``Scores = Float[...]``)."""
    seen: Counter = Counter()
    for path in mods.values():
        for node in ast.parse(path.read_text()).body:
            if (isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name)
                    and isinstance(node.value, ast.Subscript) and isinstance(node.value.value, ast.Name)
                    and node.value.value.id in ARRAY_KINDS):
                seen[node.targets[0].id] += 1
    return seen


def model_kind_files(root: Path) -> list[str]:
    """The files a new openpi model kind touches: those of ``openpi_hooks``, ``libero_runner`` and
    ``benchmarks`` whose code (docstrings aside) branches on a kind's name (``kind == "pi0_fast"``,
    ``kind in ("pi0", "pi05")``) or spells a list or table of kinds (two or more kind names in one tuple,
    list, set, dict or ``Literal``)."""
    out = subprocess.check_output(["git", "ls-files", "openpi_hooks/*.py", "libero_runner/*.py", "benchmarks/*.py"],
                                  cwd=root, text=True)

    def names(node) -> set[str]:
        if isinstance(node, ast.Dict):
            node = ast.Tuple(elts=[k for k in node.keys if k is not None])
        if isinstance(node, ast.Subscript):
            node = node.slice
        values = node.elts if isinstance(node, ast.Tuple | ast.List | ast.Set) else [node]
        return {v.value for v in values if isinstance(v, ast.Constant) and v.value in MODEL_KINDS}

    found = []
    for rel in out.split():
        path = root / rel
        if not path.exists():
            continue
        branches = (isinstance(node, ast.Compare) and any(names(c) for c in (node.left, *node.comparators))
                    for node in ast.walk(ast.parse(path.read_text())))
        lists = (isinstance(node, ast.Tuple | ast.List | ast.Set | ast.Dict | ast.Subscript) and len(names(node)) >= 2
                 for node in ast.walk(ast.parse(path.read_text())))
        if any(branches) or any(lists):
            found.append(rel)
    return sorted(found)


def _code_nodes(path: Path):
    """The AST nodes of a module, docstrings aside (a docstring may name anything)."""
    tree = ast.parse(path.read_text())
    docs = {id(n.body[0].value) for n in ast.walk(tree)
            if isinstance(n, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef) and n.body
            and isinstance(n.body[0], ast.Expr) and isinstance(n.body[0].value, ast.Constant)}
    return [n for n in ast.walk(tree) if id(n) not in docs]


def _tracked(root: Path, *patterns: str) -> list[Path]:
    out = subprocess.check_output(["git", "ls-files", *patterns], cwd=root, text=True)
    return [root / rel for rel in out.split() if (root / rel).exists()]


FLAG_RULE_NAMES = ("above", "at_or_above")  # safe_jax.method.conformal.FLAG_RULES


def flag_rule_files(root: Path) -> list[str]:
    """The files a new flag rule touches: those whose code spells a rule's name or compares a score with a
    band or threshold itself (``s > band``) instead of calling ``conformal.flags``."""
    found = []
    for path in _tracked(root, "safe_jax/*.py", "openpi_hooks/*.py", "libero_runner/*.py", "benchmarks/*.py"):
        for node in _code_nodes(path):
            spells = isinstance(node, ast.Constant) and node.value in FLAG_RULE_NAMES
            sides = (node.left, *node.comparators) if isinstance(node, ast.Compare) else ()
            compares = (any(isinstance(op, ast.Gt | ast.GtE) for op in getattr(node, "ops", ()))
                        and not any(isinstance(x, ast.Constant) for x in sides)  # a range check, not a flag
                        and any(w in ast.unparse(x).lower() for x in sides for w in ("band", "threshold")))
            if spells or compares:
                found.append(str(path.relative_to(root)))
                break
    return sorted(found)


def baseline_row_files(root: Path) -> list[str]:
    """The files a new baseline row touches beside its own detector module: those that define registry
    entries (``Baseline(key=...)``) and those whose code lists two or more baseline keys in one tuple, list,
    set or dict (a table that enumerates the rows)."""
    files = _tracked(root, "safe_jax/*.py", "openpi_hooks/*.py", "libero_runner/*.py", "benchmarks/*.py")
    keys, defining = set(), set()
    for path in files:
        for node in _code_nodes(path):
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "Baseline":
                for kw in node.keywords:
                    if kw.arg == "key" and isinstance(kw.value, ast.Constant):
                        keys.add(kw.value.value)
                        defining.add(str(path.relative_to(root)))
    found = set(defining)
    for path in files:
        for node in _code_nodes(path):
            if isinstance(node, ast.Dict):
                node = ast.Tuple(elts=[k for k in node.keys if k is not None])
            if (isinstance(node, ast.Tuple | ast.List | ast.Set)
                    and sum(isinstance(v, ast.Constant) and v.value in keys for v in node.elts) >= 2):
                found.add(str(path.relative_to(root)))
                break
    return sorted(found)


def counts(root: Path) -> dict:
    mods = project_files(root)
    graph, nested = import_graph(mods)
    lines = sorted(((len(p.read_text().splitlines()), m) for m, p in mods.items()), reverse=True)
    types = array_type_definitions(mods)
    return {
        "modules": len(mods),
        "import_cycles": cycles(graph),
        "imports_against_the_arrows": sorted([m, t] for m in graph for t in graph[m] if rank(t) > rank(m)),
        "largest_modules": [[m, n] for n, m in lines[:10]],
        "function_level_imports": len(nested),
        "array_types_defined_twice": sorted(name for name, k in types.items() if k > 1),
        "readme_lines": len((root / "README.md").read_text().splitlines()),
        "files_a_new_model_kind_touches": model_kind_files(root),
        "files_a_new_flag_rule_touches": flag_rule_files(root),
        "files_a_new_baseline_row_touches": baseline_row_files(root),
    }


def missing_module_rows(root: Path) -> list[str]:
    """Rows of architecture.md's module table (``| `file` | group | job |``) for the modules it does
    not name yet, the job being the first sentence of the module's docstring."""
    page = (root / "docs" / "architecture.md").read_text()
    rows = []
    for module, path in project_files(root).items():
        rel = str(path.relative_to(root))
        if f"`{rel}`" in page:
            continue
        group = ORDER[rank(module)].rpartition(".")[2]
        doc = (ast.get_docstring(ast.parse(path.read_text())) or "").strip()
        first = " ".join(doc.split("\n\n")[0].split()).split(". ")[0].rstrip(".")
        job = first.replace("|", "\\|")  # a bar inside a cell would end it
        rows.append(f"| `{rel}` | {group} | {job} |")
    return rows


def main() -> None:
    if "--missing-module-rows" in sys.argv:
        print("\n".join(missing_module_rows(Path.cwd())))
        return
    result = counts(Path.cwd())
    if "--json" in sys.argv:
        print(json.dumps(result, indent=1))
        return
    print(f"modules: {result['modules']}")
    print(f"import cycles: {len(result['import_cycles'])}", *(" <-> ".join(c) for c in result["import_cycles"]))
    print(f"imports against the arrows: {len(result['imports_against_the_arrows'])}",
          *(f"{m} -> {t}" for m, t in result["imports_against_the_arrows"]))
    print("largest modules:", ", ".join(f"{m} {n}" for m, n in result["largest_modules"]))
    print(f"function-level imports: {result['function_level_imports']}")
    print(f"array types defined in more than one module: {len(result['array_types_defined_twice'])}",
          " ".join(result["array_types_defined_twice"]))
    print(f"README lines: {result['readme_lines']}")
    kind_files = result["files_a_new_model_kind_touches"]
    print(f"files a new model kind touches (branch on or list the kinds): {len(kind_files)}", " ".join(kind_files))
    rule_files = result["files_a_new_flag_rule_touches"]
    print(f"files a new flag rule touches (spell a rule or compare with a band): {len(rule_files)}",
          " ".join(rule_files))
    row_files = result["files_a_new_baseline_row_touches"]
    print(f"files a new baseline row touches beside its detector (registries, tables of rows): {len(row_files)}",
          " ".join(row_files))


if __name__ == "__main__":
    main()
