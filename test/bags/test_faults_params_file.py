"""Fault catalogue, params files (issue 23), the pure parser `ccnext_core.bags.params_file`.

Which issue item each test covers:
- item 3 (no blocking read of a user path): test_fifo_or_device_params_file_is_one_error_at_once
- item 10 (a params file that cannot be read is an error): test_binary_garbage_is_an_error_naming_the_file
- bounded (nesting depth, alias expansion, line length; no huge repr):
  test_5000_deep_nesting_is_refused_without_recursion_error, test_alias_bomb_is_refused_at_once,
  test_long_line_and_huge_file_are_refused, test_an_error_never_shows_a_huge_value
- clear (values typed as ROS 2 types them): test_values_are_typed_as_rcl_types_them,
  test_param_value_typed_like_dash_p
- clear (every error about a file names the file): test_every_params_file_error_names_the_file

The node and CLI sides of the same items are in test/ros/test_faults_params.py.
"""

import os
import resource
import threading
import time

import pytest

from ccnext_core.bags import params_file
from ccnext_core.errors import ParamsFileError

MAX_DEPTH = 32


def read_params_file(path, node_name):
    return params_file.read_params_file(path, node_name)

HEADER = "depth_node:\n  ros__parameters:\n"


def _write(tmp_path, text, name="params.yaml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def _read_within(path, seconds=10.0):
    """read_params_file(path) on a thread: (exception or result, seconds); a hang fails the test."""
    outcome = {}

    def read():
        try:
            outcome["value"] = read_params_file(path, "depth_node")
        except BaseException as err:  # noqa: BLE001 - the test inspects whatever came
            outcome["value"] = err

    start = time.monotonic()
    thread = threading.Thread(target=read, daemon=True)
    thread.start()
    thread.join(seconds)
    if thread.is_alive():   # the old reader blocks in open(FIFO): unblock it so the thread can end
        fd = os.open(path, os.O_WRONLY | os.O_NONBLOCK) if os.path.exists(path) else None
        if fd is not None:
            os.close(fd)
        pytest.fail(f"read_params_file({path}) still blocked after {seconds} s")
    return outcome["value"], time.monotonic() - start


@pytest.mark.timeout(60)
def test_fifo_or_device_params_file_is_one_error_at_once(tmp_path):
    fifo = tmp_path / "params.fifo"
    os.mkfifo(fifo)
    err, seconds = _read_within(fifo)
    assert isinstance(err, ParamsFileError), err
    assert str(fifo) in str(err) and "FIFO" in str(err) and seconds < 5
    err, _ = _read_within("/dev/zero")          # a device that never ends
    assert isinstance(err, ParamsFileError) and "/dev/zero" in str(err) and "device" in str(err)


def test_binary_garbage_is_an_error_naming_the_file(tmp_path):
    path = tmp_path / "garbage.yaml"
    path.write_bytes(bytes(range(256)) * 8)
    with pytest.raises(ParamsFileError, match=r"params file .*garbage.yaml is not UTF-8 text"):
        read_params_file(path, "depth_node")


@pytest.mark.timeout(60)
def test_5000_deep_nesting_is_refused_without_recursion_error(tmp_path):
    # One bracket a line: no line is long, only the nesting is deep (PyYAML's composer recursed).
    path = _write(tmp_path, HEADER + "    x: " + "[\n" * 5000 + "]\n" * 5000)
    with pytest.raises(ParamsFileError, match=f"nests deeper than {MAX_DEPTH} levels") as info:
        read_params_file(path, "depth_node")
    assert str(path) in str(info.value)
    # the limit leaves room for real files: depth_node / ros__parameters / a.b.c.d
    ok = _write(tmp_path, HEADER + "    qos_overrides:\n      /a:\n        subscription:\n"
                "          reliability: reliable\n", "ok.yaml")
    assert read_params_file(ok, "depth_node") == {"qos_overrides": {"/a": {"subscription": {
        "reliability": "reliable"}}}}


def _alias_bomb(levels: int) -> str:
    lines = ['a0: &a0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for level in range(1, levels + 1):
        lines.append(f"a{level}: &a{level} [" + ", ".join([f"*a{level - 1}"] * 10) + "]")
    return HEADER + "".join(f"    {line}\n" for line in lines)


@pytest.mark.timeout(60)
@pytest.mark.parametrize("levels", [2, 9])   # 1000 strings (the old parser took it), 10^10 (43 s, 2.4 GB)
def test_alias_bomb_is_refused_at_once(tmp_path, levels):
    path = _write(tmp_path, _alias_bomb(levels))
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    start = time.monotonic()
    with pytest.raises(ParamsFileError, match=r"YAML alias \*a0 .*aliases.*\(line 4\)") as info:
        read_params_file(path, "depth_node")
    seconds = time.monotonic() - start
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert str(path) in str(info.value)
    assert seconds < 5 and grown_mb < 50, (seconds, grown_mb)


def test_long_line_and_huge_file_are_refused(tmp_path):
    long_line = _write(tmp_path, HEADER + "    backend: " + "x" * 100_000 + "\n", "long.yaml")
    with pytest.raises(ParamsFileError, match=r"long.yaml: line 3 is 100013 characters long, more than the "
                                              r"4096 allowed") as info:
        read_params_file(long_line, "depth_node")
    assert len(str(info.value)) < 300
    huge = _write(tmp_path, HEADER + "    # padding\n" * 200_000, "huge.yaml")
    with pytest.raises(ParamsFileError, match=r"huge.yaml: is \d+ bytes, more than the 1048576 allowed"):
        read_params_file(huge, "depth_node")


def test_an_error_never_shows_a_huge_value(tmp_path):
    # A ~600 KB string in lines of 3000 characters (a block scalar): within every limit, so the error
    # comes from the value check, which must show a cut, escaped value.
    from ccnext_ros.params import ParameterError, load_params_file

    block = "".join("      " + "\u202e" * 10 + "y" * 2990 + "\n" for _ in range(200))   # RTL override
    path = _write(tmp_path, HEADER + "    backend: |\n" + block)
    with pytest.raises(ParameterError, match="parameter 'backend' must be one of auto, ccnext, sgbm") as info:
        load_params_file(path)
    message = str(info.value)
    assert len(message) < 400 and "\u202e" not in message and "characters)" in message, message[:500]
    # A list nested in itself (what aliases make): the repr itself is bounded, not only cut afterwards.
    from ccnext_ros.params import build_config

    nested = ["lol"]
    for _ in range(20):                     # 2^20 leaves: a 9 MB repr
        nested = [nested, nested]
    with pytest.raises(ParameterError, match="parameter 'sync_slop' must be float, got list") as info:
        build_config({"sync_slop": nested})
    assert len(str(info.value)) < 400


@pytest.mark.parametrize("text, value", [
    ("1e-20", 1e-20), ("1.0e-20", 1e-20), ("5", 5), ("-5", -5), ("0x10", 16), ("010", 8), ("08", 8.0),
    ("1.5", 1.5), (".inf", float("inf")), ("-.Inf", float("-inf")), ("99999999999999999999", 1e20),
    ("yes", True), ("On", True), ("n", False), ("FALSE", False), ("null", "null"), ("~", "~"),
    ("1_000", "1_000"), ("1e-400", "1e-400"), ("1:30", "1:30"), ("abc", "abc"),
])
def test_values_are_typed_as_rcl_types_them(text, value):
    ros_scalar = params_file.ros_scalar
    assert ros_scalar(text) == value and type(ros_scalar(text)) is type(value)
    document = params_file.parse_params_text(f"{HEADER}    v: {text}\n    q: '{text}'\n")
    block = document["depth_node"]["ros__parameters"]
    assert block["v"] == value and block["q"] == text      # quoted: always the string


def test_values_from_a_file_reach_the_config_typed(tmp_path):
    from ccnext_ros.params import load_params_file

    path = _write(tmp_path, HEADER + "    temporal_alpha: 1e-2\n    sync_slop: 2e-2\n    rectify: yes\n")
    config = load_params_file(path)
    assert (config.temporal_alpha, config.sync_slop, config.rectify) == (0.01, 0.02, True)


def test_param_value_typed_like_dash_p():
    parse_param_value = params_file.parse_param_value
    assert parse_param_value("1e-20") == 1e-20 and parse_param_value("'5'") == "5"
    assert parse_param_value("") == "" and parse_param_value("true") is True
    with pytest.raises(ParamsFileError, match=r"--param x=\[1: the value is not valid YAML"):
        parse_param_value("[1", "--param x=[1")
    with pytest.raises(ParamsFileError, match="alias"):
        parse_param_value("*a", "--param x=*a")


@pytest.mark.parametrize("text, message", [
    ("depth_node:\n  ros__parameters: [1, 2]\n", "'depth_node: ros__parameters' must be a mapping"),
    ("[1, 2]\n", "must hold a mapping of node names"),
    ("depth_node:\n  ros__parameters:\n    x: [\n", "is not valid YAML"),
    ("a: 1\n---\nb: 2\n", "more than one YAML document"),
    (HEADER + "    min_depth:\n", "parameter 'min_depth' has no value"),
    ("other:\n  ros__parameters:\n    a: 1\n", "has no 'depth_node:' or '/\\*\\*:' section"),
])
def test_every_params_file_error_names_the_file(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ParamsFileError, match=message) as info:
        read_params_file(path, "depth_node")
    assert str(path) in str(info.value) and "\n" not in str(info.value)
    missing = tmp_path / "missing.yaml"
    with pytest.raises(ParamsFileError, match=f"cannot read params file {missing}: does not exist"):
        read_params_file(missing, "depth_node")


@pytest.mark.parametrize("name, fqn, applies", [
    ("/**", "/kitti/depth_node", True), ("/**/depth_node", "/depth_node", True),
    ("/**/depth_node", "/kitti/depth_node", True), ("depth_node", "/depth_node", True),
    ("depth_node", "/kitti/depth_node", False), ("/kitti/*", "/kitti/depth_node", True),
    ("/*/depth_node", "/depth_node", False), ("kitti/depth_node", "/kitti/depth_node", True),
])
def test_which_sections_apply_to_a_node(name, fqn, applies):
    # what the node's start-up warning ("no section for ...") relies on; item 10
    assert params_file.section_applies(name, fqn) is applies
    document = params_file.parse_params_text("kitti:\n  depth_node:\n    ros__parameters:\n      a: 1\n"
                                             "/**:\n  ros__parameters:\n    b: 2\n")
    assert sorted(params_file.section_names(document)) == ["/**", "kitti/depth_node"]
