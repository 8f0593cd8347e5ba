"""ccnext_core must stay importable without ROS: no rclpy, rosidl*, *_msgs or ccnext_ros imports."""

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[2] / "ccnext_core"
MODULES = sorted(CORE.rglob("*.py"))


def forbidden(module: str) -> bool:
    top = module.split(".")[0]
    return top in ("rclpy", "ccnext_ros") or top.startswith("rosidl") or top.endswith("_msgs")


def imported_modules(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.lineno, node.module
        elif isinstance(node, ast.Call) and node.args and isinstance(node.args[0], ast.Constant):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in ("import_module", "__import__") and isinstance(node.args[0].value, str):
                yield node.lineno, node.args[0].value


def test_the_check_itself():
    bad = ("rclpy", "rclpy.node", "rosidl_runtime_py", "sensor_msgs.msg", "stereo_msgs", "ccnext_ros.x")
    for name in bad:
        assert forbidden(name), name
    for name in ("numpy", "torch", "rosbags.typesys", "cv2", "ccnext_core.stereo.geometry"):
        assert not forbidden(name), name
    code = "import numpy\nfrom sensor_msgs.msg import Image\nimportlib.import_module('rclpy')\n"
    assert [m for _, m in imported_modules(ast.parse(code)) if forbidden(m)] == ["sensor_msgs.msg", "rclpy"]


@pytest.mark.parametrize("path", MODULES, ids=[str(p.relative_to(CORE)) for p in MODULES])
def test_core_module_imports_no_ros(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    offenders = [f"line {line}: {module}" for line, module in imported_modules(tree) if forbidden(module)]
    assert not offenders, f"{path.name} imports ROS: {offenders}"
