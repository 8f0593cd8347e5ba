"""Small pieces the command-line tools share (ccnext-bench, ccnext-export, the GPU check)."""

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
