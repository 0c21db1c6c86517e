"""Import layers, checked from the source files (docs/design.md section 1).

A module of a stage imports only from its own stage, lower stages and the
foundation; the foundation imports no stage; nothing in the package imports
the dispatcher ``vertiadaptor.cli`` (tests may call ``cli.main``); no modules
import each other in a cycle. Every import counts, function-local ones
included.
"""

from __future__ import annotations

import ast
import dataclasses
import itertools
import os
import subprocess
import sys
from collections import deque
from pathlib import Path

PACKAGE = "vertiadaptor"
STAGES = ("worlds", "sim", "dataset", "collect", "embed", "models", "evaluate", "plan", "navigate", "report", "demo")
# Top-level modules every stage may import; they import no stage.
FOUNDATION = ("control", "errors", "files", "frames", "devices", "checkpoints", "parallel", "commandline", "progress", "resume",
              "trainer", "validate", "ranges")
# Above every stage: it loads the stages' command modules by name with importlib (which this parse does not
# see, by design), and nothing imports it.
DISPATCHER = "cli"
SRC = Path(__file__).resolve().parents[1] / "src"


@dataclasses.dataclass(frozen=True)
class Import:
    """One package-internal import, resolved to absolute module names."""

    file: Path
    line: int
    importer: str
    target: str
    statement: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}: {self.statement}"


def _module_name(root: Path, file: Path) -> str:
    parts = file.relative_to(root).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(root: Path, file: Path, modules: set[str]) -> list[Import]:
    """The imports of ``file`` that name modules of the package (targets resolved to known modules)."""
    importer = _module_name(root, file)
    package = importer if file.name == "__init__.py" else importer.rpartition(".")[0]
    rel = file.relative_to(root)
    found = []
    for node in ast.walk(ast.parse(file.read_text(), str(file))):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: ``level - 1`` packages up from this file's package
                up = package.split(".")[: package.count(".") + 2 - node.level]
                base = ".".join([*up, *([node.module] if node.module else [])])
            # ``from M import n`` imports the module M.n when there is one, else a name of M
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for target in dict.fromkeys(targets):
            if target == PACKAGE or target.startswith(PACKAGE + "."):
                found.append(Import(rel, node.lineno, importer, target, ast.unparse(node)))
    return found


def _layer(module: str) -> int | None:
    """-1 for the foundation, the stage's index for a stage, one above the last stage for the dispatcher,
    None for a module in no layer."""
    top = module.split(".")[1] if "." in module else None
    if top is None or top in FOUNDATION:
        return -1
    if top == DISPATCHER:
        return len(STAGES)
    return STAGES.index(top) if top in STAGES else None


def _describe(layer: int) -> str:
    return "foundation" if layer < 0 else "the dispatcher" if layer == len(STAGES) else f"stage {STAGES[layer]}"


def _find_cycle(graph: dict[str, set[str]], start: str, within: set[str]) -> list[str]:
    """A shortest cycle through ``start`` inside ``within`` (breadth-first), as [start, ..., start]."""
    parent: dict[str, str] = {}
    queue = deque([start])
    while queue:
        node = queue.popleft()
        for nxt in sorted(graph[node] & within):
            if nxt == start:
                path = [node]
                while path[-1] != start:
                    path.append(parent[path[-1]])
                return [*reversed(path), start]
            if nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    raise AssertionError(f"{start} is on no cycle")


def _strongly_connected(graph: dict[str, set[str]]) -> list[set[str]]:
    """Tarjan's strongly connected components of ``graph``."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    components: list[set[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while v not in component:
                component.add(stack.pop())
            on_stack.difference_update(component)
            components.append(component)

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return components


def check_layers(root: Path) -> list[str]:
    """Every layer violation and import cycle among ``root/vertiadaptor/**/*.py``, one message each."""
    root = Path(root)
    files = sorted((root / PACKAGE).rglob("*.py"))
    modules = {_module_name(root, f) for f in files}
    imports = [imp for f in files for imp in _imports(root, f, modules)]
    problems = []
    for imp in imports:
        have, want = _layer(imp.importer), _layer(imp.target)
        if want == len(STAGES):
            problems.append(f"{imp}: {imp.importer} imports the dispatcher {imp.target}, which nothing imports "
                            "(call the stages' Python functions)")
        elif have is None:
            problems.append(f"{imp.file}: {imp.importer} is in no layer (add it to STAGES or FOUNDATION)")
        elif want is None:
            problems.append(f"{imp}: {imp.target} is in no layer (add it to STAGES or FOUNDATION)")
        elif want > have:
            problems.append(f"{imp}: {imp.importer} ({_describe(have)}) imports {imp.target} "
                            f"({_describe(want)}), a higher layer")
    graph: dict[str, set[str]] = {m: set() for m in modules}
    where: dict[tuple[str, str], Import] = {}
    for imp in imports:
        if imp.target in modules and imp.target != imp.importer:
            graph[imp.importer].add(imp.target)
            where.setdefault((imp.importer, imp.target), imp)
    for component in _strongly_connected(graph):
        if len(component) > 1:
            cycle = _find_cycle(graph, min(component), component)
            edges = "; ".join(str(where[a, b]) for a, b in itertools.pairwise(cycle))
            more = f" (and more cycles among {sorted(component)})" if len(component) > len(cycle) - 1 else ""
            problems.append(f"import cycle {cycle}: {edges}{more}")
    return sorted(dict.fromkeys(problems))


def test_the_package_keeps_its_import_layers():
    problems = check_layers(SRC)
    assert not problems, "import layer violations (docs/design.md section 1):\n" + "\n".join(problems)


def test_the_planner_api_and_the_planner_import_without_mujoco():
    """The simulator alone needs MuJoCo: with ``mujoco`` unimportable the API a planner calls still imports."""
    code = ("import sys; sys.modules['mujoco'] = None\n"
            "import vertiadaptor.models.api, vertiadaptor.plan\n"
            "print(sorted(m for m in sys.modules if m.startswith('vertiadaptor.sim.')))")
    env = {**os.environ, "PYTHONPATH": str(SRC)}
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    assert "vertiadaptor.sim.simulator" not in done.stdout, done.stdout


def test_the_checker_reports_an_upward_import_and_a_cycle(tmp_path):
    sources = {
        "__init__.py": "",
        "files.py": "def helper():\n    from .models import va\n",
        "sim/__init__.py": "",
        "sim/x.py": "import math\n\nfrom ..collect.exploration import y\n",
        "collect/__init__.py": "",
        "collect/exploration.py": "from ..sim import x\ny = 1\n",
        "models/__init__.py": "",
        "models/va.py": "from . import basis\n",
        "models/basis.py": "def fit():\n    from vertiadaptor.models.va import VA\n",
        "cli.py": "from .errors import E\n",
        "errors.py": "E = 1\n",
        "demo/__init__.py": "",
        "demo/stages.py": "def run():\n    from ..cli import main\n",
    }
    for name, text in sources.items():
        (tmp_path / PACKAGE / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / PACKAGE / name).write_text(text)
    problems = check_layers(tmp_path)
    assert len(problems) == 5, problems
    assert ("vertiadaptor/demo/stages.py:2: from ..cli import main: vertiadaptor.demo.stages imports the "
            "dispatcher vertiadaptor.cli, which nothing imports (call the stages' Python functions)") in problems
    upward = [p for p in problems if p.startswith("vertiadaptor/sim/x.py:3: from ..collect.exploration import y:")]
    assert upward and "(stage sim) imports vertiadaptor.collect.exploration (stage collect)" in upward[0]
    assert any(p.startswith("vertiadaptor/files.py:2: from .models import va: vertiadaptor.files (foundation)")
               for p in problems)
    assert ("import cycle ['vertiadaptor.collect.exploration', 'vertiadaptor.sim.x', "
            "'vertiadaptor.collect.exploration']") in "\n".join(problems)
    assert ("import cycle ['vertiadaptor.models.basis', 'vertiadaptor.models.va', 'vertiadaptor.models.basis']: "
            "vertiadaptor/models/basis.py:2: from vertiadaptor.models.va import VA; "
            "vertiadaptor/models/va.py:1: from . import basis") in problems
