"""The package layout's import rules (docs/ARCHITECTURE.md), read from the source with ``ast``.

Every import counts, also those inside functions: a lazy import still ties the modules together.
"""

from __future__ import annotations

import ast
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]

# subpackage -> the ccnext_core subpackages it may import ("top" = errors.py / cli.py)
CORE_RULES = {
    "model": {"top"},
    "stereo": {"top"},
    "bags": {"top", "stereo"},
    "runtime": {"top", "model", "stereo", "bags"},
    "scenes": {"top", "stereo", "bags"},
    "evaluation": {"top", "model", "stereo", "bags", "runtime", "scenes"},
    "training": {"top", "model", "stereo", "bags", "runtime", "scenes", "evaluation"},
}
ROS_PREFIXES = ("rclpy", "rosidl", "rcl_interfaces", "builtin_interfaces", "launch", "launch_ros",
                "lifecycle_msgs", "diagnostic_msgs", "sensor_msgs", "stereo_msgs", "std_msgs",
                "geometry_msgs", "message_filters", "cv_bridge", "image_geometry")
MAX_TOP_LEVEL_CORE_MODULES = 8
# ccnext_ros modules at the top that may use the bag tools: the demo runs a bag through them.
ROS_TOP_USING_BAG = {"ccnext_ros.demo"}


def _modules(root: Path) -> dict[str, Path]:
    mods = {}
    for package in ("ccnext_core", "ccnext_ros"):
        for path in sorted((root / package).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            mods[".".join(parts)] = path
    return mods


def _imports(name: str, path: Path, known: dict[str, Path]) -> list[tuple[str, str]]:
    """(imported name, its module in ``known`` or the external top-level name) for every import."""
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                source = ".".join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ""
            for alias in node.names:
                full = f"{source}.{alias.name}"
                found.append((alias.name, full if full in known else source))
        elif isinstance(node, ast.Import):
            found.extend((alias.name, alias.name) for alias in node.names)
    return found


def _group(module: str) -> str:
    """"ccnext_core.model.network" -> "model"; "ccnext_core.errors" -> "top"."""
    parts = module.split(".")
    return parts[1] if len(parts) > 2 else "top"


def violations(root: Path) -> list[str]:
    """Every broken layout rule under ``root`` (a checkout), one line each."""
    mods = _modules(root)
    graph: dict[str, set[str]] = {}
    problems = []
    for name, path in mods.items():
        graph[name] = set()
        for imported, target in _imports(name, path, mods):
            if target.split(".")[0] in ROS_PREFIXES and name.startswith("ccnext_core"):
                problems.append(f"{name} imports ROS ({target})")
            if target not in mods or target == name:
                continue
            graph[name].add(target)
            if imported.startswith("_") and not imported.startswith("__") and target != name:
                problems.append(f"{name} imports the private name {imported} of {target}")
            if name.startswith("ccnext_core") and target.startswith("ccnext_ros"):
                problems.append(f"{name} imports {target}: ccnext_core never imports ccnext_ros")
            if name.startswith("ccnext_core") and target.startswith("ccnext_core"):
                mine, theirs = _group(name), _group(target)
                if mine != "top" and theirs != mine and theirs not in CORE_RULES.get(mine, set()):
                    problems.append(f"{name} imports {target}: {mine}/ may import only "
                                    f"{', '.join(sorted(CORE_RULES.get(mine, set())))}")
                if mine == "top" and theirs != "top" and name != "ccnext_core":
                    problems.append(f"{name} (top level) imports {target}: only the package's lazy names may")
            if (name.startswith("ccnext_ros.") and not name.startswith("ccnext_ros.bag")
                    and target.startswith("ccnext_ros.bag") and name not in ROS_TOP_USING_BAG):
                problems.append(f"{name} imports {target}: the nodes never import the bag tools")
    problems.extend(f"import circle: {' -> '.join(cycle)}" for cycle in _cycles(graph))
    top = [p for p in (root / "ccnext_core").glob("*.py")]
    if len(top) > MAX_TOP_LEVEL_CORE_MODULES:
        problems.append(f"ccnext_core has {len(top)} top-level modules "
                        f"(at most {MAX_TOP_LEVEL_CORE_MODULES})")
    for init in sorted((root / "ccnext_core").glob("*/__init__.py")) + [root / "ccnext_ros/bag/__init__.py"]:
        doc = ast.get_docstring(ast.parse(init.read_text())) or ""
        if "Holds:" not in doc or "May import:" not in doc:
            problems.append(f"{init.relative_to(root)}: docstring must say what it holds and may import")
    return problems


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, int] = {}
    stack: list[str] = []
    cycles = []

    def visit(node: str) -> None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                cycles.append(stack[stack.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt)
        stack.pop()
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node)
    return cycles


def test_the_layout_keeps_its_import_rules():
    assert violations(REPO) == []


def test_every_subpackage_is_listed_in_the_rules():
    packages = {p.parent.name for p in (REPO / "ccnext_core").glob("*/__init__.py")}
    assert packages == set(CORE_RULES)


@pytest.fixture
def scratch(tmp_path: Path) -> Path:
    for package in ("ccnext_core", "ccnext_ros"):
        shutil.copytree(REPO / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    return tmp_path


def _append(path: Path, line: str) -> None:
    path.write_text(path.read_text() + f"\n\ndef _probe():\n    {line}\n")


FORBIDDEN = [
    ("stereo/geometry.py", "from ccnext_core.model.network import CCNeXt", "stereo/ may import only"),
    ("bags/io.py", "from ccnext_core.runtime.backend import CCNeXtBackend", "bags/ may import only"),
    ("model/network.py", "import rclpy", "imports ROS"),
    ("stereo/sgbm.py", "from ccnext_ros.params import build_config", "never imports ccnext_ros"),
    ("../ccnext_ros/depth_node.py", "from ccnext_ros.bag.process import process_bag",
     "never import the bag tools"),
    ("stereo/sync.py", "from ccnext_core.stereo.sgbm import _private_helper", "private name"),
    ("model/config.py", "from ccnext_core.model.network import CCNeXt", "import circle"),
]


@pytest.mark.parametrize("module, line, expected", FORBIDDEN)
def test_a_forbidden_import_is_reported(scratch, module, line, expected):
    _append(scratch / "ccnext_core" / module, line)
    found = violations(scratch)
    assert any(expected in problem for problem in found), found


def test_too_many_top_level_modules_are_reported(scratch):
    for i in range(MAX_TOP_LEVEL_CORE_MODULES):
        (scratch / "ccnext_core" / f"extra_{i}.py").write_text('"""x."""\n')
    assert any("top-level modules" in p for p in violations(scratch))


def test_test_files_have_unique_names():
    """pytest imports test files by their base name (no packages under test/): two files of one name in
    two folders stop the whole run at collection ("import file mismatch")."""
    seen: dict[str, Path] = {}
    clashes = []
    for path in sorted((REPO / "test").rglob("test_*.py")):
        if path.name in seen:
            clashes.append(f"{seen[path.name].relative_to(REPO)} and {path.relative_to(REPO)}")
        seen.setdefault(path.name, path)
    assert not clashes, clashes
