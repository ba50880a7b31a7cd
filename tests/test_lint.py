"""The code style is enforced: ruff's lint rules and its formatter (pyproject.toml)."""

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _ruff(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ruff", *args], cwd=ROOT, capture_output=True, text=True)


def test_ruff_lint_passes():
    result = _ruff("check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_ruff_format_is_applied():
    result = _ruff("format", "--check", ".")
    assert result.returncode == 0, result.stdout + result.stderr


def test_library_never_imports_server():
    offenders = [
        str(path.relative_to(ROOT))
        for path in (ROOT / "ultradp").rglob("*.py")
        if any(line.lstrip().startswith(("import server", "from server")) for line in path.read_text().splitlines())
    ]
    assert offenders == []


def _module_imports() -> dict[str, set[str]]:
    """Every ``ultradp`` module → the ``ultradp`` modules it imports, at module level or inside
    a function (a deferred import is still a dependency)."""
    modules = {}
    for path in (ROOT / "ultradp").rglob("*.py"):
        name = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        modules[name.removesuffix(".__init__")] = path
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            elif isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            else:
                continue
            graph[name] |= {t for t in targets if t in modules and t != name}
    return graph


# The package's layers, bottom first (docs/architecture.md): a module imports only from its own
# layer or those below it.
LAYERS = [
    {
        "ultradp",
        "ultradp.documents",
        "ultradp.geometry",
        "ultradp.robot_description",
        "ultradp.processes",
        "ultradp.task",
    },
    {"ultradp.control"},
    {"ultradp.sim"},
    {"ultradp.data"},
    {"ultradp.models"},
    {"ultradp.policies"},
    {"ultradp.faults", "ultradp.scan"},
    {"ultradp.generate", "ultradp.eval", "ultradp.train"},
    {"ultradp.cli"},
]


def _layer(module: str) -> int:
    for depth in (2, 1):
        unit = ".".join(module.split(".")[:depth])
        for index, layer in enumerate(LAYERS):
            if unit in layer:
                return index
    raise AssertionError(f"{module} is in no layer of LAYERS")


def test_no_module_imports_a_layer_above_its_own():
    graph = _module_imports()
    upward = sorted(f"{a} → {b}" for a, targets in graph.items() for b in targets if _layer(b) > _layer(a))
    assert upward == []


def test_the_import_graph_has_no_cycle():
    graph = _module_imports()
    state: dict[str, int] = {}  # 1: on the current path, 2: done
    cycles = []

    def visit(module: str, path: list[str]) -> None:
        state[module] = 1
        for target in sorted(graph[module]):
            if state.get(target) == 1:
                cycles.append(" → ".join([*path[path.index(target) :], target]))
            elif target not in state:
                visit(target, [*path, target])
        state[module] = 2

    for module in sorted(graph):
        if module not in state:
            visit(module, [module])
    assert cycles == []


def test_loading_a_learned_policy_imports_no_training_code():
    code = (
        "import sys; import ultradp.policies.learned, ultradp.policies.registry; "
        "print(sorted(m for m in sys.modules if m.startswith(('ultradp.train', 'ultradp.eval'))))"
    )
    result = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert result.stdout.strip() == "[]"
