"""Damage-tolerant reading of rosbag2 sqlite3 (.db3) storage files.

sqlite stores no checksums, so a flipped byte inside a message payload cannot be detected; what
sqlite does detect (malformed pages, a truncated file) is reported as ``Damage`` per message row
(``start``/``end`` are row ids there, not bytes) and reading goes on with the rows it can still
reach: the row list comes from the timestamp index, else a table scan, else by probing row ids one
by one. The file is opened read-only and immutable: nothing is ever written next to it.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Iterator
from pathlib import Path
from urllib.request import pathname2url

from .bag_damage import Damage
from .errors import BagError

_MISSES_BEFORE_STOP = 256           # consecutive unknown row ids that end probing


class SqliteFile:
    """One .db3 file; ``report`` receives each ``Damage`` once. Raises ``BagError`` when unreadable."""

    def __init__(self, path: Path, report: Callable[[Damage], None]) -> None:
        self.path, self._report = path, report
        try:
            uri = f"file:{pathname2url(str(path.resolve()))}?mode=ro&immutable=1"
            self._db = sqlite3.connect(uri, uri=True)
        except sqlite3.Error as err:
            raise BagError(f"{path}: cannot open sqlite3 bag: {err}") from err
        try:
            self.topics = {tid: (name, msgtype) for tid, name, msgtype in
                           self._db.execute("SELECT id, name, type FROM topics")}
        except sqlite3.Error as err:
            self._db.close()
            raise BagError(f"{path}: not a readable sqlite3 bag ({err})") from err
        self.rows = self._list_rows()   # (timestamp, id, topic id), log-time order
        self.counts: dict[int, int] = {}
        for _, _, tid in self.rows:
            self.counts[tid] = self.counts.get(tid, 0) + 1
        self.start_ns = self.rows[0][0] if self.rows else None
        self.end_ns = max(r[0] for r in self.rows) if self.rows else None

    def close(self) -> None:
        self._db.close()

    def _damage(self, first_id: int, end_id: int, reason: str) -> None:
        self._report(Damage(self.path, first_id, end_id, None, None, f"sqlite: {reason}", "rows"))

    def _list_rows(self) -> list[tuple[int, int, int]]:
        for query in ("SELECT timestamp, id, topic_id FROM messages ORDER BY timestamp, id",
                      "SELECT timestamp, id, topic_id FROM messages NOT INDEXED"):
            try:
                return sorted(self._db.execute(query).fetchall())
            except sqlite3.Error:
                continue
        return self._probe_rows()

    def _probe_rows(self) -> list[tuple[int, int, int]]:
        rows, bad, misses, row_id = [], [], 0, 1
        while misses < _MISSES_BEFORE_STOP:
            try:
                found = self._db.execute("SELECT timestamp, topic_id FROM messages WHERE id = ?",
                                         (row_id,)).fetchone()
            except sqlite3.Error as err:
                bad.append((row_id, str(err)))
                found = None
            if found is None:
                misses += 1
            else:
                misses = 0
                rows.append((found[0], row_id, found[1]))
            row_id += 1
        last = max((r[1] for r in rows), default=0)
        lost = sorted({i for i, _ in bad} | (set(range(1, last + 1)) - {r[1] for r in rows}))
        reasons = dict(bad)
        start = None
        for i, row in enumerate(lost):
            start = row if start is None else start
            if i + 1 == len(lost) or lost[i + 1] != row + 1:
                self._damage(start, row + 1, reasons.get(start, "message rows unreadable (table damaged)"))
                start = None
        if not rows:
            raise BagError(f"{self.path}: sqlite3 bag damaged beyond recovery (no message row readable)")
        return sorted(rows)

    def messages(self, topic_ids: set[int] | None) -> Iterator[tuple[tuple[int, int], int, int, bytes]]:
        """((timestamp, id), topic id, timestamp, data) of each readable row in log-time order."""
        for timestamp, row_id, tid in self.rows:
            if topic_ids is not None and tid not in topic_ids:
                continue
            try:
                found = self._db.execute("SELECT data FROM messages WHERE id = ?", (row_id,)).fetchone()
            except sqlite3.Error as err:
                self._damage(row_id, row_id + 1, str(err))
                continue
            if found is None or not isinstance(found[0], bytes):
                self._damage(row_id, row_id + 1, "message row lost its data")
                continue
            yield (timestamp, row_id), tid, timestamp, found[0]
