"""Small pieces the command-line tools share (ccnext-bench, ccnext-export, the GPU check, the bag tools)."""

from __future__ import annotations


def parse_sizes(text: str) -> list[tuple[int, int]]:
    """"640x192,1280x384" -> [(640, 192), (1280, 384)] as (width, height); ValueError naming the bad item."""
    sizes = []
    for item in text.split(","):
        try:
            width, height = (int(v) for v in item.lower().split("x"))
        except ValueError as err:
            raise ValueError(f"size {item!r} is not WIDTHxHEIGHT") from err
        sizes.append((width, height))
    return sizes


def printable(text: object, limit: int = 200) -> str:
    """`text` safe for a terminal: control characters and non-printables escaped, at most `limit` characters.

    For every string that comes from a file (topic names, types, metadata, paths inside a bag) before a
    tool prints it: an escape sequence in a bag must not reach the user's terminal as such, and a huge
    value is cut (with its length said) instead of flooding it.
    """
    s = text if isinstance(text, str) else str(text)
    cut = len(s) > limit
    s = s[:limit]
    out = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return f"{out}... ({len(text) if isinstance(text, str) else '?'} characters)" if cut else out
