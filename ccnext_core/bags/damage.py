"""What a damage-tolerant bag reader skipped, and why (re-exported by ``ccnext_core.bags.io``)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from ccnext_core.cli import printable

SKIPPED, RECOVERED, UNCHECKED = "skipped", "recovered", "unchecked"


@dataclass(frozen=True)
class Damage:
    """One skipped, recovered or unverifiable piece of a bag.

    path: the storage file (.mcap / .db3). start, end: byte range [start, end) in that file; for
    lost sqlite3 rows (``what`` "rows", ``reason`` starting with "sqlite") they are message row ids
    [start, end), since sqlite does not tell byte offsets. first_ns, last_ns: log-time range of
    the messages lost when known (chunk index or chunk header), else None. what: "chunk",
    "records", "summary", "rows", ...
    status: "skipped" (messages lost), "recovered" (damaged, but read around without losing a
    message: a bad summary replaced by a scan of the data section) or "unchecked" (a chunk written
    without a CRC, read but not verifiable; only ``BagReader.verify`` lists those).
    """

    path: Path
    start: int
    end: int
    first_ns: int | None
    last_ns: int | None
    reason: str
    what: str = "chunk"
    status: str = SKIPPED

    @property
    def messages_lost(self) -> bool:
        return self.status == SKIPPED

    def describe(self) -> str:
        """One line, e.g. 'skipped chunk at bytes A-B (messages t0..t1): CRC mismatch'."""
        unit = "rows" if self.what == "rows" else "bytes"
        times = "" if self.first_ns is None else f" (messages {self.first_ns}..{self.last_ns})"
        # a reason may quote the file (a sqlite error, a record field): escaped for the terminal
        reason = printable(self.reason, 500)
        return f"{self.status} {self.what} at {unit} {self.start}-{self.end}{times}: {reason}"
