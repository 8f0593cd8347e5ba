"""ccnext_core.paths: a FIFO, socket, device or folder named as a file gives one error at once."""

from __future__ import annotations

import os
import socket
import threading

import pytest

from ccnext_core.paths import (
    check_directory,
    check_file_or_directory,
    check_not_symlink,
    check_regular_file,
    read_regular_file,
)


class MyError(ValueError):
    pass


def _in_thread(fn, timeout: float = 5.0):
    """Run fn in a daemon thread; fail (instead of hanging the suite) when it does not return."""
    box: dict = {}

    def run():
        try:
            box["value"] = fn()
        except Exception as err:  # noqa: BLE001 - handed to the test
            box["error"] = err

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "the call blocked"
    return box


def test_fifo_is_refused_at_once_by_check_and_read(tmp_path):
    fifo = tmp_path / "mask.png"
    os.mkfifo(fifo)
    for fn in (lambda: check_regular_file(fifo, "mask_image", MyError),
               lambda: read_regular_file(fifo, "mask_image", MyError)):
        box = _in_thread(fn)
        assert isinstance(box.get("error"), MyError)
        assert "a FIFO" in str(box["error"]) and str(fifo) in str(box["error"])


def test_socket_device_folder_and_missing(tmp_path):
    sock_path = tmp_path / "s"
    server = socket.socket(socket.AF_UNIX)
    server.bind(str(sock_path))
    try:
        with pytest.raises(MyError, match="a socket"):
            read_regular_file(sock_path, "weights", MyError)
    finally:
        server.close()
    with pytest.raises(MyError, match="a character device"):
        box = _in_thread(lambda: read_regular_file("/dev/zero", "weights", MyError))
        raise box["error"]
    with pytest.raises(MyError, match="a directory"):
        check_regular_file(tmp_path, "weights", MyError)
    with pytest.raises(MyError, match="does not exist"):
        read_regular_file(tmp_path / "nope", "weights", MyError)
    with pytest.raises(MyError, match="not a folder"):
        check_directory("/dev/null", "bag", MyError)
    with pytest.raises(MyError, match="not a file or folder"):
        box = _in_thread(lambda: check_file_or_directory("/dev/zero", "bag", MyError))
        raise box["error"]


def test_regular_file_is_read_and_size_limit_holds(tmp_path):
    f = tmp_path / "p.yaml"
    f.write_bytes(b"x" * 100)
    assert read_regular_file(f) == b"x" * 100
    assert read_regular_file(f, max_bytes=100) == b"x" * 100
    with pytest.raises(MyError, match="100 bytes, more than the 99"):
        read_regular_file(f, "params file", MyError, max_bytes=99)
    link = tmp_path / "link"
    link.symlink_to(f)
    assert check_regular_file(link) == link          # a link to a regular file is fine to read
    with pytest.raises(MyError, match="symbolic link"):
        check_not_symlink(link, "output", MyError)
    assert check_not_symlink(tmp_path / "absent") == tmp_path / "absent"


def test_printable_escapes_control_characters_and_cuts_long_text():
    from ccnext_core.cli import printable

    assert printable("/camera/left") == "/camera/left"
    assert printable("a\x1b[2Jb\n") == "a\\x1b[2Jb\\n"
    assert "\x1b" not in printable("\x1b]0;owned\x07")
    long = printable("x" * 1000, limit=10)
    assert long.startswith("x" * 10 + "...") and "1000 characters" in long
    assert printable("ünïcode") == "ünïcode"
