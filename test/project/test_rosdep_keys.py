"""package.xml's rosdep keys resolve on Ubuntu 24.04 / Jazzy, and the install docs give the rest (issue 26).

test/project/rosdep_keys.yaml is a dated copy of the keys read in ros/rosdistro (its header names the commit):
the system keys of rosdep/python.yaml and the ROS packages of jazzy/distribution.yaml.
"""

import re
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
KEYS = yaml.safe_load((Path(__file__).parent / "rosdep_keys.yaml").read_text())
DEPEND_TAGS = ("depend", "build_depend", "build_export_depend", "exec_depend", "test_depend", "doc_depend")


def package_keys() -> set[str]:
    root = ET.parse(REPO / "package.xml").getroot()
    return {element.text.strip() for tag in DEPEND_TAGS for element in root.iter(tag)}


def test_every_package_xml_key_is_one_checked_in_rosdistro():
    checked = set(KEYS["system"]) | set(KEYS["ros"])
    assert package_keys(), "package.xml declares no dependency"
    assert package_keys() <= checked, f"not checked against ros/rosdistro: {sorted(package_keys() - checked)}"
    for key, install in KEYS["system"].items():      # a system key resolves to an apt package on Ubuntu
        assert set(install) == {"apt"} and install["apt"], key
    for package, (repository, version) in KEYS["ros"].items():
        assert repository and re.fullmatch(r"\d+\.\d+\.\d+-\d+", version), package


def test_keys_rosdep_cannot_give_as_tested_are_left_to_the_pip_step():
    assert not package_keys() & set(KEYS["not_declared"])
    header = (Path(__file__).parent / "rosdep_keys.yaml").read_text().split("\nsystem:")[0]
    assert re.search(r"commit [0-9a-f]{40} \(\d{4}-\d{2}-\d{2}\)", header) and "read on 20" in header


def test_install_docs_give_rosdep_then_one_pip_step_with_the_pinned_cpu_torch():
    setup = (REPO / "scripts" / "setup.sh").read_text()
    pinned = re.search(r'pip install "torch==([0-9.]+)"', setup).group(1)
    for page in (REPO / "README.md", REPO / "docs" / "INSTALLING.md"):
        text = page.read_text()
        assert "rosdep install --from-paths src --ignore-src -y" in text, page.name
        pip = [line for line in text.splitlines()          # the commands that install torch
               if re.match(r"\s*(python3? -m )?pip install", line) and "torch" in line]
        assert pip and all(f'"torch=={pinned}"' in line and "--index-url https://download.pytorch.org/whl/cpu"
                           in line for line in pip), (page.name, pip)
    installing = (REPO / "docs" / "INSTALLING.md").read_text()
    assert "--break-system-packages" in installing and "--system-site-packages" in installing
    assert "PEP 668" in installing
