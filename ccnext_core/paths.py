"""User paths checked before anything reads them: a FIFO, socket or device never blocks a reader.

Every file the node or a tool opens because a parameter or an argument names it (masks, weights,
params files, bags, manifests) goes through here first. `open(FIFO)` blocks until a writer appears
and a character device can be read forever, so the check runs on the opened descriptor itself
(`O_NONBLOCK`, then `fstat`): there is no window between checking and reading that a swap of the path
could use.

The functions raise the caller's own error class (`error=`), so each subsystem keeps its errors. The
path in an error is `shown_path`: escaped and bounded, since it may come from a remote parameter change.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Callable
from pathlib import Path

from ccnext_core.cli import printable

_PATH_SHOWN = 300   # characters of a path in an error (PATH_MAX is 4096; a longer one is an attack)

# What `fstat` says a path is, for the error line.
_KINDS = ((stat.S_ISFIFO, "a FIFO"), (stat.S_ISSOCK, "a socket"), (stat.S_ISCHR, "a character device"),
          (stat.S_ISBLK, "a block device"), (stat.S_ISDIR, "a directory"), (stat.S_ISREG, "a regular file"))


def shown_path(path: str | os.PathLike) -> str:
    """`path` for an error line: control characters escaped, at most _PATH_SHOWN characters (then its
    length): a path set by a parameter may hold terminal escapes or be megabytes long."""
    return printable(os.fspath(path), _PATH_SHOWN)


def kind_of(mode: int) -> str:
    """'a FIFO', 'a directory', ... for an `st_mode`."""
    for test, name in _KINDS:
        if test(mode):
            return name
    return "not a regular file"


def _checked(path: str | os.PathLike, what: str, error: type[Exception], accept: Callable[[int], bool],
             wanted: str) -> Path:
    """`path` if `accept(st_mode)` (symlinks followed); else `error` naming it and what it is instead."""
    p = Path(path)
    try:
        mode = p.stat().st_mode
    except FileNotFoundError as err:
        raise error(f"{what} {shown_path(p)} does not exist") from err
    except OSError as err:
        raise error(f"{what} {shown_path(p)} cannot be read: {err.strerror or err}") from err
    if not accept(mode):
        raise error(f"{what} {shown_path(p)} is {kind_of(mode)}, not {wanted}")
    return p


def check_regular_file(path: str | os.PathLike, what: str = "file",
                       error: type[Exception] = ValueError) -> Path:
    """`path` if it names a regular file (symlinks followed); else `error` naming it, at once.

    Never opens the path, so nothing blocks; use `read_regular_file` to read it race-free.
    """
    return _checked(path, what, error, stat.S_ISREG, "a regular file")


def check_directory(path: str | os.PathLike, what: str = "folder",
                    error: type[Exception] = ValueError) -> Path:
    """`path` if it names a directory (symlinks followed); else `error` naming it."""
    return _checked(path, what, error, stat.S_ISDIR, "a folder")


def check_file_or_directory(path: str | os.PathLike, what: str = "path",
                            error: type[Exception] = ValueError) -> Path:
    """`path` if it names a regular file or a directory (a bag may be either)."""
    return _checked(path, what, error, lambda mode: stat.S_ISREG(mode) or stat.S_ISDIR(mode),
                    "a file or folder")


def read_regular_file(path: str | os.PathLike, what: str = "file", error: type[Exception] = ValueError,
                      max_bytes: int | None = None,
                      head_limit: Callable[[bytes], int | None] | None = None) -> bytes:
    """The bytes of the regular file `path`; `error` naming it for anything else, never blocking.

    max_bytes: refuse a file larger than this (checked on the descriptor before reading).
    head_limit: called with the first chunk read (up to 1 MiB) before the rest is read; may raise,
    or return a tighter max_bytes (e.g. from an image header), so a huge file is refused unread.
    """
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError as err:
        raise error(f"{what} {shown_path(p)} does not exist") from err
    except OSError as err:
        try:   # a socket cannot be opened at all (ENXIO): say what it is
            mode = os.stat(p).st_mode
        except OSError:
            mode = stat.S_IFREG
        if not stat.S_ISREG(mode):
            raise error(f"{what} {shown_path(p)} is {kind_of(mode)}, not a regular file") from err
        raise error(f"{what} {shown_path(p)} cannot be read: {err.strerror or err}") from err
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise error(f"{what} {shown_path(p)} is {kind_of(info.st_mode)}, not a regular file")
        if max_bytes is not None and info.st_size > max_bytes:
            raise error(f"{what} {shown_path(p)} is {info.st_size} bytes, more than the {max_bytes} allowed")
        chunks, left = [], (max_bytes + 1 if max_bytes is not None else None)
        while True:
            chunk = os.read(fd, 1 << 20 if left is None else min(1 << 20, left))
            if not chunk:
                break
            chunks.append(chunk)
            if head_limit is not None and len(chunks) == 1:
                tighter = head_limit(chunk)
                if tighter is not None and info.st_size > tighter:
                    raise error(f"{what} {shown_path(p)} is {info.st_size} bytes, more than the {tighter} "
                                "its header allows")
                if tighter is not None and left is not None:
                    left = min(left, tighter + 1)
                elif tighter is not None:
                    left = tighter + 1
                max_bytes = tighter if tighter is not None else max_bytes
            if left is not None:
                left -= len(chunk)
                if left <= 0:
                    raise error(f"{what} {shown_path(p)} grew past the {max_bytes} bytes allowed while read")
        return b"".join(chunks)
    except OSError as err:
        raise error(f"{what} {shown_path(p)} cannot be read: {err.strerror or err}") from err
    finally:
        os.close(fd)


def check_not_symlink(path: str | os.PathLike, what: str = "path",
                      error: type[Exception] = ValueError) -> Path:
    """`path` if it is not a symbolic link (it may be absent); else `error` naming it and its target.

    For everything a tool deletes, renames or writes inside a folder it owns: following a link there
    would touch a place outside that folder.
    """
    p = Path(path)
    if p.is_symlink():
        target = shown_path(os.readlink(p))
        raise error(f"{what} {shown_path(p)} is a symbolic link (to {target}); refusing to write through it: "
                    "remove it or choose another path")
    return p
