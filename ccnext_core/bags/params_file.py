"""ROS 2 parameter files (`--params-file` YAML) read without ROS, for the offline tools.

    /**:                      # wildcard section: every node
      ros__parameters:
        min_depth: 1.0
    /**/depth_node:           # the node in any namespace (also `depth_node:`, `/ns/depth_node:`)
      ros__parameters:
        sgbm: {...}           # nested mappings are dotted names: sgbm.x

`read_params_file` returns the flat {name: value} that applies to one node name, as
`--ros-args --params-file` would set it: wildcard sections first, node-specific ones override them,
later sections override earlier ones. Validation of the values is the caller's (ccnext_ros.params).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from ccnext_core.errors import ParamsFileError

# Parameters whose mapping value is one parameter, not a namespace of dotted names.
OPAQUE_MAPPINGS = ("qos_overrides",)


def node_sections(document: Mapping[str, Any], node_name: str) -> list[Mapping[str, Any]]:
    """The ros__parameters blocks of a params document that apply to `node_name`, wildcards first."""
    wildcard, specific = [], []
    for key, section in document.items():
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            continue
        name = str(key).strip("/")
        block = section["ros__parameters"] or {}
        if not isinstance(block, Mapping):
            raise ParamsFileError(f"'{key}: ros__parameters' must be a mapping")
        if name in ("**", "*"):
            wildcard.append(block)
        elif name == node_name or name.split("/")[-1] == node_name:
            specific.append(block)
    return wildcard + specific


def flatten(block: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings -> ROS's dotted names (`a: {b: 1}` is parameter a.b)."""
    flat = {}
    for key, value in block.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and name not in OPAQUE_MAPPINGS:
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def read_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """{name: value} that a ROS 2 params file sets on the node `node_name`.

    Raises ParamsFileError (one line) for a missing or unreadable file, bad YAML, a document
    that is not a mapping of node names, or no section for the node.
    """
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as err:
        raise ParamsFileError(f"cannot read params file {path}: {err.strerror}") from err
    except yaml.YAMLError as err:
        raise ParamsFileError(f"params file {path} is not valid YAML: {err}".replace("\n", " ")) from err
    if not isinstance(document, Mapping):
        raise ParamsFileError(f"params file {path} must hold a mapping of node names")
    sections = node_sections(document, node_name)
    if not sections:
        raise ParamsFileError(
            f"params file {path} has no '{node_name}:' or '/**:' section with ros__parameters")
    values: dict[str, Any] = {}
    for block in sections:
        values.update(flatten(block))
    return values
