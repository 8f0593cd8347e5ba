"""docs/DEPTH_NODE.md's depth_node parameter table (linked from the README) is the one params.py generates
(names, defaults, ranges, text)."""

from pathlib import Path

from ccnext_ros.params import PARAMETERS, markdown_table

DEPTH_NODE_DOC = Path(__file__).resolve().parents[2] / "docs" / "DEPTH_NODE.md"


def test_readme_parameter_table_is_generated_from_params():
    table = markdown_table()
    assert table.count("\n") == len(PARAMETERS) + 1
    assert "| `image_qos_reliability` | string | `auto` | auto, best_effort, reliable |" in table
    assert "| `input_width` | int | `640` | [64, 4096] x32 |" in table
    assert table in DEPTH_NODE_DOC.read_text(), (
        "docs/DEPTH_NODE.md's parameter table differs from ccnext_ros/params.py; regenerate it with "
        "python -c 'from ccnext_ros.params import markdown_table; print(markdown_table())'")
    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    assert "](docs/DEPTH_NODE.md#parameters)" in readme, "the README must link the parameter table"
