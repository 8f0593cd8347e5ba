"""The README's depth_node parameter table is the one params.py generates (names, defaults, ranges, text)."""

from pathlib import Path

from ccnext_ros.params import PARAMETERS, markdown_table

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_parameter_table_is_generated_from_params():
    table = markdown_table()
    assert table.count("\n") == len(PARAMETERS) + 1
    assert "| `image_qos_reliability` | string | `auto` | auto, best_effort, reliable |" in table
    assert "| `input_width` | int | `640` | [64, 4096] x32 |" in table
    assert table in README.read_text(), (
        "README's parameter table differs from ccnext_ros/params.py; regenerate it with "
        "python -c 'from ccnext_ros.params import markdown_table; print(markdown_table())'")
