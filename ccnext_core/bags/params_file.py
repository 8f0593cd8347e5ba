"""ROS 2 parameter files (`--params-file` YAML) read without ROS, for the offline tools and the node.

    /**:                      # wildcard section: every node
      ros__parameters:
        min_depth: 1.0
    /**/depth_node:           # the node in any namespace (also `depth_node:`, `/ns/depth_node:`)
      ros__parameters:
        sgbm: {...}           # nested mappings are dotted names: sgbm.x

`read_params_file` returns the flat {name: value} that applies to one node name, as
`--ros-args --params-file` would set it: wildcard sections first, node-specific ones override them,
later sections override earlier ones. Validation of the values is the caller's (ccnext_ros.params).

Values are typed the way ROS 2's own parser (rcl_yaml_param_parser) types them, not by PyYAML's
YAML 1.1 rules: an unquoted scalar is a bool if it is one of ROS's words (true/yes/on/y, false/no/
off/n in three casings), else an int if C's `strtol(..., 0)` reads all of it, else a double if
`strtod` reads all of it without a range error (so `1e-20` is a double, which YAML 1.1 calls a
string), else a string; quoted scalars are strings. Like rcl, aliases (`*name`, `<<: *name`) are
refused. `parse_param_value` types one `NAME=VALUE` value the same way (what `-p name:=value` does).

The file is read through `ccnext_core.paths.read_regular_file` (a FIFO or device never blocks) and
parsed with limits, so that no file can hang or exhaust a tool: its size (`MAX_FILE_BYTES`), the
length of a line (`MAX_LINE_CHARS`), the nesting depth (`MAX_DEPTH`) and the number of YAML nodes
(`MAX_NODES`). The tree is built from PyYAML's event stream with an explicit stack (PyYAML's own
composer recurses, and a 5000-deep file ends in RecursionError there). Every error is one line
naming the file, and shows file text only through `ccnext_core.cli.printable` (escaped, cut).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from ccnext_core.cli import printable
from ccnext_core.errors import ParamsFileError
from ccnext_core.paths import read_regular_file

# Parameters whose mapping value is one parameter, not a namespace of dotted names.
OPAQUE_MAPPINGS = ("qos_overrides",)

MAX_FILE_BYTES = 1 << 20      # the project's params files are a few KB
MAX_LINE_CHARS = 4096
MAX_DEPTH = 32                # mappings / sequences inside each other (node, ros__parameters, a.b.c ...)
MAX_NODES = 100_000           # scalars, mappings and sequences in one document

# rcl_yaml_param_parser's bool words (get_value in parse.c): only these, only unquoted.
_TRUE = frozenset(("Y", "y", "yes", "Yes", "YES", "true", "True", "TRUE", "on", "On", "ON"))
_FALSE = frozenset(("N", "n", "no", "No", "NO", "false", "False", "FALSE", "off", "Off", "OFF"))
# ... and its YAML special floats, in these spellings only.
_YAML_SPECIAL_FLOATS = {
    **dict.fromkeys((".nan", ".NaN", ".NAN"), math.nan),
    **dict.fromkeys((".inf", ".Inf", ".INF", "+.inf", "+.Inf", "+.INF"), math.inf),
    **dict.fromkeys(("-.inf", "-.Inf", "-.INF"), -math.inf)}
# What C's strtol(text, &end, 0) reads whole: sign, then hex, octal (leading 0) or decimal.
_C_INT = re.compile(r"[ \t\n\v\f\r]*([+-]?)(0[xX][0-9a-fA-F]+|0[0-7]*|[1-9][0-9]*)\Z")
# What strtod reads whole: decimal with optional exponent, hex float, inf/infinity, nan[(chars)].
_C_DECIMAL = re.compile(r"[ \t\n\v\f\r]*[+-]?([0-9]+\.?[0-9]*|\.[0-9]+)([eE][+-]?[0-9]+)?\Z")
_C_HEX_FLOAT = re.compile(r"[ \t\n\v\f\r]*[+-]?0[xX]([0-9a-fA-F]+\.?[0-9a-fA-F]*|\.[0-9a-fA-F]+)"
                          r"([pP][+-]?[0-9]+)?\Z")
_C_INF_NAN = re.compile(r"[ \t\n\v\f\r]*([+-]?)(inf|infinity|nan(\([0-9A-Za-z_]*\))?)\Z", re.I)
_INT64 = (-(1 << 63), (1 << 63) - 1)
_STR_TAG = "tag:yaml.org,2002:str"
_Loader = getattr(yaml, "CSafeLoader", yaml.SafeLoader)   # libyaml's event parser where installed


def ros_scalar(text: str, style: str | None = None, tag: str | None = None) -> bool | int | float | str:
    """One YAML scalar typed as ROS 2 types it: bool, int (int64), float or str.

    style: PyYAML's scalar style (None plain, "'" or '"' quoted, "|" / ">" block); quoted -> str.
    tag: an explicit `!!str` keeps the text a string.
    """
    if style in ("'", '"') or tag == _STR_TAG:   # libyaml says "" for plain, PyYAML None
        return text
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    match = _C_INT.match(text)
    if match:
        digits = match.group(2)
        base = 16 if digits[:2] in ("0x", "0X") else 8 if len(digits) > 1 and digits[0] == "0" else 10
        value = int(digits, base) * (-1 if match.group(1) == "-" else 1)
        if _INT64[0] <= value <= _INT64[1]:
            return value
        # out of int64: strtol sets ERANGE and rcl tries strtod next
    if text in _YAML_SPECIAL_FLOATS:
        return _YAML_SPECIAL_FLOATS[text]
    value = _c_double(text)
    return text if value is None else value


def _c_double(text: str) -> float | None:
    """strtod's value of all of `text`, or None where it would not read all of it or set ERANGE."""
    if _C_DECIMAL.match(text):
        value = float(text.strip())
    elif _C_HEX_FLOAT.match(text):
        body = text.strip()
        sign = -1.0 if body.startswith("-") else 1.0
        body = body.lstrip("+-")
        try:
            value = sign * float.fromhex(body if "p" in body.lower() else body + "p0")
        except OverflowError:
            return None
    else:
        match = _C_INF_NAN.match(text)
        if not match:
            return None
        value = math.nan if match.group(2).lower().startswith("nan") else math.inf
        return -value if match.group(1) == "-" else value
    if math.isinf(value):
        return None                     # overflow: ERANGE
    if value == 0.0 and re.search(r"[1-9a-fA-F]", text.split("e")[0].split("E")[0].split("p")[0]):
        return None                     # underflow to zero: ERANGE
    if 0.0 < abs(value) < 2.2250738585072014e-308:
        return None                     # subnormal: glibc sets ERANGE
    return value


def _build(text: str, source: str, not_yaml: str = " is not valid YAML") -> Any:
    """The one YAML document of `text` as dicts, lists and ROS-typed scalars, within the limits.

    Raises ParamsFileError naming `source` (and the line) for bad YAML or a limit passed.
    """
    def fail(problem: str, mark: Any = None) -> ParamsFileError:
        where = f" (line {mark.line + 1})" if mark is not None else ""
        return ParamsFileError(f"{source}: {problem}{where}")

    for number, line in enumerate(text.splitlines(), 1):
        if len(line) > MAX_LINE_CHARS:
            raise fail(f"line {number} is {len(line)} characters long, more than the {MAX_LINE_CHARS} "
                       "allowed")
    # Each open collection: [container, its pending key (mappings; _NO_KEY while a key is due)].
    stack: list[list[Any]] = []
    root: Any = None
    documents = nodes = 0

    def place(value: Any, mark: Any, key_text: str | None = None) -> None:
        """Put a built value where the innermost open collection wants it; `key_text`: a scalar's
        text, taken as the key where a mapping waits for one."""
        nonlocal root
        if not stack:
            root = value
            return
        top = stack[-1]
        if isinstance(top[0], list):
            top[0].append(value)
        elif top[1] is _NO_KEY:
            if key_text is None:
                raise fail("a mapping key must be a plain name, not a mapping or list", mark)
            top[1] = key_text
        else:
            top[0][top[1]] = value
            top[1] = _NO_KEY

    try:
        for event in yaml.parse(text, Loader=_Loader):   # an event stream: no recursion, any depth
            if isinstance(event, yaml.AliasEvent):
                raise fail(f"YAML alias *{printable(event.anchor, 40)} (ROS 2 params files cannot use "
                           "aliases or merge keys; write the values out)", event.start_mark)
            if isinstance(event, yaml.DocumentStartEvent):
                documents += 1
                if documents > 1:
                    raise fail("holds more than one YAML document", event.start_mark)
                continue
            if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent, yaml.ScalarEvent)):
                nodes += 1
                if nodes > MAX_NODES:
                    raise fail(f"holds more than {MAX_NODES} YAML values", event.start_mark)
            if isinstance(event, yaml.ScalarEvent):
                waits_for_key = bool(stack) and isinstance(stack[-1][0], dict) and stack[-1][1] is _NO_KEY
                place(None if waits_for_key else _scalar_value(event), event.start_mark, event.value)
            elif isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
                if len(stack) >= MAX_DEPTH:
                    raise fail(f"nests deeper than {MAX_DEPTH} levels", event.start_mark)
                container: Any = {} if isinstance(event, yaml.MappingStartEvent) else []
                place(container, event.start_mark)
                stack.append([container, _NO_KEY])
            elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
                stack.pop()
    except yaml.YAMLError as err:
        # PyYAML's own text quotes the line; the problem and its line number are enough here.
        problem = printable(" ".join(str(getattr(err, "problem", None) or err).split()), 200)
        mark = getattr(err, "problem_mark", None)
        where = f", line {mark.line + 1}" if mark is not None else ""
        raise ParamsFileError(f"{source}{not_yaml} ({problem}{where})") from err
    return root


class _NoKey:
    """Marks a mapping that waits for its next key."""


_NO_KEY = _NoKey()


def _scalar_value(event: Any) -> bool | int | float | str | None:
    """The ROS-typed value of a scalar event; None for an empty plain one (`name:` with nothing)."""
    if not event.style and event.value == "" and event.tag is None:
        return None
    return ros_scalar(event.value, event.style, event.tag)


def parse_params_text(text: str, source: str = "params file") -> Any:
    """The document of params-file `text` (ROS-typed, limits as for a file); `source` names it in errors."""
    return _build(text, source)


def parse_param_value(text: str, source: str = "--param") -> Any:
    """One `NAME=VALUE` value typed as `-p name:=value` types it (`1e-20` is a float, `'5'` a string).

    An empty text is the empty string. Raises ParamsFileError naming `source` (e.g. "--param NAME=VALUE").
    """
    if text == "":
        return ""
    value = _build(text, source, ": the value is not valid YAML")
    return "" if value is None else value


def node_sections(document: Mapping[str, Any], node_name: str,
                  source: str = "params file") -> list[Mapping[str, Any]]:
    """The ros__parameters blocks of a params document that apply to `node_name`, wildcards first."""
    wildcard, specific = [], []
    for key, section in document.items():
        if not isinstance(section, Mapping) or "ros__parameters" not in section:
            continue
        name = str(key).strip("/")
        block = section["ros__parameters"] or {}
        if not isinstance(block, Mapping):
            raise ParamsFileError(f"{source}: '{printable(key, 80)}: ros__parameters' must be a mapping")
        if name in ("**", "*"):
            wildcard.append(block)
        elif name == node_name or name.split("/")[-1] == node_name:
            specific.append(block)
    return wildcard + specific


def section_names(document: Mapping[str, Any]) -> list[str]:
    """The node names of a params document's `ros__parameters` sections, as written, with the
    namespaces of the nested form (`ns: {node: {ros__parameters: ...}}` is `ns/node`)."""
    names, pending = [], [("", document)]
    while pending:
        prefix, mapping = pending.pop()
        for key, value in mapping.items():
            if not isinstance(value, Mapping):
                continue
            name = f"{prefix}/{str(key).strip('/')}" if prefix else str(key)
            if "ros__parameters" in value:
                names.append(name)
            else:
                pending.append((name, value))
    return names


def section_applies(name: str, node_fqn: str) -> bool:
    """Whether the section `name` of a params file applies to the node `node_fqn` (`/ns/node`), with
    rcl's wildcards: `/**` any number of namespace tokens, `*` one token; a name without a leading
    `/` is absolute all the same (`depth_node` is `/depth_node` only)."""
    full = name if name.startswith("/") else f"/{name}"
    pattern = re.escape(full).replace(r"/\*\*", r"(/[^/]+)*").replace(r"\*", r"[^/]+")
    return re.fullmatch(pattern, node_fqn) is not None


def flatten(block: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings -> ROS's dotted names (`a: {b: 1}` is parameter a.b)."""
    flat = {}
    for key, value in block.items():   # recursion bounded: read_params_document's depth limit
        name = f"{prefix}{key}"
        if isinstance(value, Mapping) and name not in OPAQUE_MAPPINGS:
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def read_params_document(path: str | Path) -> Any:
    """The parsed document of the params file `path` (see the module docstring); ParamsFileError."""
    path = Path(path)
    what = "params file"
    try:
        data = read_regular_file(path, what, ParamsFileError, MAX_FILE_BYTES)
    except ParamsFileError as err:
        reason = str(err).removeprefix(f"{what} {path} ")
        raise ParamsFileError(f"cannot read params file {path}: {reason}") from err
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ParamsFileError(f"params file {path} is not UTF-8 text (byte 0x{data[err.start]:02x} at offset "
                              f"{err.start}): a YAML file is expected") from err
    return _build(text, f"params file {path}")


def check_params_file(path: str | Path) -> Any:
    """Read and check the params file `path` as the node does before ROS reads it: a regular file, text,
    YAML within the limits, a mapping of node names whose `ros__parameters` are mappings. Returns the
    document; ParamsFileError (one line naming the file) otherwise."""
    document = read_params_document(path)
    source = f"params file {path}"
    if not isinstance(document, Mapping):
        raise ParamsFileError(f"{source} must hold a mapping of node names (found "
                              f"{'nothing' if document is None else type(document).__name__})")
    node_sections(document, "", source)   # every ros__parameters block must be a mapping
    return document


def read_params_file(path: str | Path, node_name: str) -> dict[str, Any]:
    """{name: value} that a ROS 2 params file sets on the node `node_name`.

    Raises ParamsFileError (one line naming the file) for a missing, unreadable or not regular file,
    bad YAML, a limit passed, a document that is not a mapping of node names, or no section for the
    node.
    """
    document = check_params_file(path)
    sections = node_sections(document, node_name, f"params file {path}")
    if not sections:
        raise ParamsFileError(
            f"params file {path} has no '{node_name}:' or '/**:' section with ros__parameters")
    values: dict[str, Any] = {}
    for block in sections:
        values.update(flatten(block))
    empty = sorted(name for name, value in values.items() if value is None)
    if empty:   # rcl refuses them too ("No value at line N")
        raise ParamsFileError(f"params file {path}: parameter '{printable(empty[0], 80)}' has no value")
    return values
