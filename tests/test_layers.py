"""Import layers, checked from the source files against docs/design.md section 1.

The design's table says which stages each stage may import and which stages are faced; the foundation is the
list in the sentence before it. A module of a stage imports only from its own stage, the foundation and the
stages its row allows; every allowed edge is used by some module (the table is the graph as it stands); a
faced stage is imported only through its face (its package and the command modules ``cli.GROUPS`` names); the
foundation imports no stage; nothing in the package imports the dispatcher ``vertiadaptor.cli`` (tests may call
``cli.main``); no modules import each other in a cycle. Every import counts, function-local ones included.
The README's diagram draws the table's direct links.
"""

from __future__ import annotations

import ast
import dataclasses
import itertools
import os
import re
import subprocess
import sys
from collections import deque
from pathlib import Path

import pytest

PACKAGE = "vertiadaptor"
# Above every stage: it loads the stages' command modules by name with importlib (which this parse does not
# see, by design), and nothing imports it.
DISPATCHER = "cli"
REPO = Path(__file__).resolve().parents[1]
SRC = REPO / "src"
DESIGN = REPO / "docs" / "design.md"
README = REPO / "README.md"


@dataclasses.dataclass(frozen=True)
class Design:
    """The layers as docs/design.md section 1 writes them: the stages lowest first, the stages each may import,
    the faced stages and the foundation modules."""

    stages: tuple[str, ...]
    allowed: dict[str, tuple[str, ...]]
    faced: frozenset[str]
    foundation: tuple[str, ...]

    def order(self, stage: str) -> int:
        return self.stages.index(stage)


def _names(cell: str) -> tuple[str, ...]:
    """The backticked names of a table cell or a sentence, in order."""
    return tuple(re.findall(r"`([^`]+)`", cell))


def read_design(text: str) -> Design:
    """The layers of the design document ``text`` (its section 1: the stage order, the foundation sentence and the
    stage table). Raises ValueError when one is missing, the order is not the table's, the table lists a stage
    twice or lets a stage import one not below it."""
    section = text.split("\n## 1.", 1)[-1].split("\n## 2.", 1)[0]
    foundation = re.search(r"foundation \(([^)]*)\)", section)
    rows = [[c.strip() for c in line.strip().strip("|").split("|")]
            for line in section.splitlines() if line.startswith("| `")]
    order = re.search(r"^```\n(\w+(?: < \w+)*)\n```", section, flags=re.M)
    if foundation is None or order is None or not rows:
        raise ValueError("docs/design.md section 1 has no foundation list, stage order or stage table")
    stages = tuple(_names(row[0])[0] for row in rows)
    if tuple(order.group(1).split(" < ")) != stages:
        raise ValueError(f"the stage order {order.group(1)!r} is not the table's rows {stages}")
    allowed = {_names(row[0])[0]: _names(row[1]) for row in rows}
    if len(set(stages)) != len(stages):
        raise ValueError(f"the stage table lists a stage twice: {stages}")
    for stage, targets in allowed.items():
        above = [t for t in targets if t not in stages[:stages.index(stage)]]
        if above:
            raise ValueError(f"the stage table lets {stage} import {above}, which are not rows above it")
    faced = frozenset(_names(row[0])[0] for row in rows if row[2] == "yes")
    return Design(stages, allowed, faced, _names(foundation.group(1)))


def direct_links(design: Design) -> dict[str, set[str]]:
    """Each stage -> the stages it may import that it does not also reach through another of them."""
    def reached(stage: str) -> set[str]:
        seen, todo = set(), list(design.allowed[stage])
        while todo:
            s = todo.pop()
            if s not in seen:
                seen.add(s)
                todo.extend(design.allowed[s])
        return seen

    return {a: {b for b in bs if not any(b in reached(c) for c in bs if c != b)}
            for a, bs in design.allowed.items()}


def readme_links(text: str, stages: tuple[str, ...]) -> dict[str, set[str]]:
    """The README's diagram (the fenced block whose lines each start with a stage): ``STAGE [-> A, B]  text``."""
    line_re = re.compile(r"(\w+)(?:\s+->\s+(\w+(?:,\s*\w+)*))?(?:\s{2,}\S.*)?")
    blocks = re.findall(r"^```\n(.*?)^```", text, flags=re.S | re.M)
    for block in blocks:
        lines = [line.rstrip() for line in block.splitlines() if line.strip()]
        matches = [line_re.fullmatch(line) for line in lines]
        if lines and all(m and m.group(1) in stages for m in matches):
            return {m.group(1): set(re.split(r",\s*", m.group(2))) if m.group(2) else set() for m in matches}
    raise ValueError("the README has no diagram block (lines 'STAGE -> STAGE, STAGE  description')")


def command_modules(root: Path) -> set[str]:
    """The modules ``cli.GROUPS`` registers (a stage's command face); none without a ``cli.py``."""
    cli = root / PACKAGE / f"{DISPATCHER}.py"
    if not cli.exists():
        return set()
    for node in ast.parse(cli.read_text()).body:
        names = [node.target] if isinstance(node, ast.AnnAssign) else getattr(node, "targets", [])
        if any(isinstance(name, ast.Name) and name.id == "GROUPS" for name in names):
            return {value.elts[0].value for value in node.value.values}
    return set()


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


def _layer(module: str, design: Design) -> int | None:
    """-1 for the foundation, the stage's index for a stage, one above the last stage for the dispatcher,
    None for a module in no layer."""
    top = module.split(".")[1] if "." in module else None
    if top is None or top in design.foundation:
        return -1
    if top == DISPATCHER:
        return len(design.stages)
    return design.order(top) if top in design.stages else None


def _describe(layer: int, design: Design) -> str:
    if layer < 0:
        return "foundation"
    return "the dispatcher" if layer == len(design.stages) else f"stage {design.stages[layer]}"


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


def check_layers(root: Path, design: Design) -> list[str]:
    """Every layer violation and import cycle among ``root/vertiadaptor/**/*.py`` against ``design``, one
    message each."""
    root = Path(root)
    files = sorted((root / PACKAGE).rglob("*.py"))
    modules = {_module_name(root, f) for f in files}
    imports = [imp for f in files for imp in _imports(root, f, modules)]
    faces = command_modules(root)
    where_used: dict[tuple[str, str], Import] = {}
    problems = []
    for imp in imports:
        have, want = _layer(imp.importer, design), _layer(imp.target, design)
        if want == len(design.stages):
            problems.append(f"{imp}: {imp.importer} imports the dispatcher {imp.target}, which nothing imports "
                            "(call the stages' Python functions)")
            continue
        if have is None:
            problems.append(f"{imp.file}: {imp.importer} is in no layer (add it to docs/design.md section 1)")
            continue
        if want is None:
            problems.append(f"{imp}: {imp.target} is in no layer (add it to docs/design.md section 1)")
            continue
        if want < 0 or have == want:
            continue
        if have < 0 or want > have:
            problems.append(f"{imp}: {imp.importer} ({_describe(have, design)}) imports {imp.target} "
                            f"({_describe(want, design)}), a higher layer")
            continue
        importer, target = design.stages[have], design.stages[want]
        where_used.setdefault((importer, target), imp)
        if target not in design.allowed[importer]:
            problems.append(f"{imp}: stage {importer} imports stage {target}, an edge docs/design.md section 1 "
                            f"does not list ({importer} may import: {', '.join(design.allowed[importer]) or 'none'})")
        elif target in design.faced and imp.target != f"{PACKAGE}.{target}" and imp.target not in faces:
            problems.append(f"{imp}: {imp.target} is past the face of {target}, a faced stage (import it from "
                            f"{PACKAGE}.{target})")
    for importer, targets in design.allowed.items():
        for target in targets:
            if (importer, target) not in where_used:
                problems.append(f"docs/design.md section 1 lets {importer} import {target}, but no module of "
                                f"{importer} does (remove it from the table)")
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
    problems = check_layers(SRC, read_design(DESIGN.read_text()))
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


def test_the_readme_diagram_draws_the_tables_direct_links():
    design = read_design(DESIGN.read_text())
    drawn, direct = readme_links(README.read_text(), design.stages), direct_links(design)
    assert drawn == direct, "README.md's diagram should draw, per stage, the stages it builds on directly:\n" + \
        "\n".join(f"{stage} -> {', '.join(sorted(direct[stage], key=design.order))}" for stage in design.stages)


FAKE_DESIGN = """# Design

## 1. Architecture

```
sim < collect < models < evaluate < demo
```

The foundation (`errors`, `files`) imports no stage.

| stage | may import | faced | why |
|---|---|---|---|
| `sim` | | no | the ground |
| `collect` | `sim` | no | drives |
| `models` | | yes | learns |
| `evaluate` | `models` | no | scores |
| `demo` | `collect` | no | runs |

## 2. Conventions
"""


def test_the_design_table_is_read_and_must_run_downward():
    design = read_design(FAKE_DESIGN)
    assert design.stages == ("sim", "collect", "models", "evaluate", "demo")
    assert design.allowed["collect"] == ("sim",) and design.allowed["sim"] == ()
    assert design.faced == {"models"} and design.foundation == ("errors", "files")
    assert direct_links(read_design(FAKE_DESIGN.replace("| `demo` | `collect` |", "| `demo` | `collect`, `sim` |"))
                        )["demo"] == {"collect"}
    with pytest.raises(ValueError, match=r"lets sim import \['collect'\], which are not rows above it"):
        read_design(FAKE_DESIGN.replace("| `sim` | |", "| `sim` | `collect` |"))
    with pytest.raises(ValueError, match=r"the stage order 'sim < models < collect < evaluate < demo' is not"):
        read_design(FAKE_DESIGN.replace("sim < collect < models", "sim < models < collect"))
    drawn = readme_links("text\n```\ndemo  -> collect, sim   runs\nsim         the ground\n```\n", design.stages)
    assert drawn == {"demo": {"collect", "sim"}, "sim": set()}


def test_the_checker_reports_each_kind_of_violation(tmp_path):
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
        "models/commands.py": "",
        "evaluate/__init__.py": "",
        "evaluate/run.py": ("from ..sim import x\nfrom ..models.basis import fit\nfrom ..models import commands\n"
                            "from ..models import VA\n"),
        "cli.py": "from .errors import E\n\nGROUPS = {'train': ('vertiadaptor.models.commands', 'train')}\n",
        "errors.py": "E = 1\n",
        "demo/__init__.py": "",
        "demo/stages.py": "def run():\n    from ..cli import main\n",
    }
    for name, text in sources.items():
        (tmp_path / PACKAGE / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / PACKAGE / name).write_text(text)
    problems = check_layers(tmp_path, read_design(FAKE_DESIGN))
    assert len(problems) == 8, problems
    assert ("vertiadaptor/demo/stages.py:2: from ..cli import main: vertiadaptor.demo.stages imports the "
            "dispatcher vertiadaptor.cli, which nothing imports (call the stages' Python functions)") in problems
    upward = [p for p in problems if p.startswith("vertiadaptor/sim/x.py:3: from ..collect.exploration import y:")]
    assert upward and "(stage sim) imports vertiadaptor.collect.exploration (stage collect)" in upward[0]
    assert any(p.startswith("vertiadaptor/files.py:2: from .models import va: vertiadaptor.files (foundation)")
               for p in problems)
    assert ("vertiadaptor/evaluate/run.py:1: from ..sim import x: stage evaluate imports stage sim, an edge "
            "docs/design.md section 1 does not list (evaluate may import: models)") in problems
    assert ("vertiadaptor/evaluate/run.py:2: from ..models.basis import fit: vertiadaptor.models.basis is past "
            "the face of models, a faced stage (import it from vertiadaptor.models)") in problems
    assert ("docs/design.md section 1 lets demo import collect, but no module of demo does (remove it from the "
            "table)") in problems
    assert ("import cycle ['vertiadaptor.collect.exploration', 'vertiadaptor.sim.x', "
            "'vertiadaptor.collect.exploration']") in "\n".join(problems)
    assert ("import cycle ['vertiadaptor.models.basis', 'vertiadaptor.models.va', 'vertiadaptor.models.basis']: "
            "vertiadaptor/models/basis.py:2: from vertiadaptor.models.va import VA; "
            "vertiadaptor/models/va.py:1: from . import basis") in problems
