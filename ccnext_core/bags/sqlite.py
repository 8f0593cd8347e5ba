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

from ccnext_core.errors import BagError
from ccnext_core.paths import check_regular_file

from .damage import RECOVERED, Damage

_MISSES_BEFORE_STOP = 256           # consecutive unknown row ids that end probing
# sqlite's own errors, and the UnicodeDecodeError Python raises for an error text or schema that a
# damaged page turned into invalid utf-8
_SQL_ERRORS = (sqlite3.Error, UnicodeDecodeError)


class SqliteFile:
    """One .db3 file; ``report`` receives each ``Damage`` once. Raises ``BagError`` when unreadable."""

    def __init__(self, path: Path, report: Callable[[Damage], None]) -> None:
        self.path, self._report = path, report
        self._reported: set[int] = set()    # first row ids of the damage reported
        check_regular_file(path, "bag file", BagError)   # sqlite would block on a FIFO
        try:
            uri = f"file:{pathname2url(str(path.resolve()))}?mode=ro&immutable=1"
            self._db = sqlite3.connect(uri, uri=True)
            self.topics = self._read_topics()
        except _SQL_ERRORS as err:
            self._db.close()
            self._db = self._repaired_copy(err)
            try:
                self.topics = self._read_topics()
            except _SQL_ERRORS as again:
                self._db.close()
                raise BagError(f"{path}: not a readable sqlite3 bag ({err})") from again
        self.rows = self._list_rows()   # (timestamp, id, topic id), log-time order
        self.counts: dict[int, int] = {}
        for _, _, tid in self.rows:
            self.counts[tid] = self.counts.get(tid, 0) + 1
        self.start_ns = self.rows[0][0] if self.rows else None
        self.end_ns = max(r[0] for r in self.rows) if self.rows else None

    def _read_topics(self) -> dict[int, tuple[str, str]]:
        # a damaged page can hold any bytes in a text column: never let decoding raise
        self._db.text_factory = lambda raw: raw.decode("utf-8", errors="replace")
        return {tid: (name, msgtype) for tid, name, msgtype in
                self._db.execute("SELECT id, name, type FROM topics")}

    def _repaired_copy(self, err: Exception) -> sqlite3.Connection:
        """An in-memory copy of a truncated file: whole pages only, header page count fixed.

        sqlite refuses a file with a torn last page or fewer pages than its header says.

        Raises BagError when the file is no sqlite database or is not truncated (nothing to repair).
        """
        data = self.path.read_bytes()
        page_size = int.from_bytes(data[16:18], "big") if len(data) >= 100 else 0
        page_size = 65536 if page_size == 1 else page_size
        if not data.startswith(b"SQLite format 3\x00") or page_size < 512:
            raise BagError(f"{self.path}: not a readable sqlite3 bag ({err})")
        pages = len(data) // page_size
        if len(data) % page_size == 0 and int.from_bytes(data[28:32], "big") <= pages:
            raise BagError(f"{self.path}: not a readable sqlite3 bag ({err})")  # not truncated
        repaired = bytearray(data[:pages * page_size])
        repaired[28:32] = pages.to_bytes(4, "big")     # in-header page count
        db = sqlite3.connect(":memory:")
        try:
            db.deserialize(bytes(repaired))
        except _SQL_ERRORS as again:
            db.close()
            raise BagError(f"{self.path}: not a readable sqlite3 bag ({err})") from again
        self._report(Damage(self.path, pages * page_size, len(data), None, None,
                            f"sqlite: file truncated after {pages} whole pages; read what they hold",
                            "file end", RECOVERED))
        return db

    def close(self) -> None:
        self._db.close()

    def _damage(self, first_id: int, end_id: int, reason: str) -> None:
        if first_id in self._reported:
            return
        self._reported.add(first_id)
        self._report(Damage(self.path, first_id, end_id, None, None, f"sqlite: {reason}", "rows"))

    def _list_rows(self) -> list[tuple[int, int, int]]:
        for query in ("SELECT timestamp, id, topic_id FROM messages ORDER BY timestamp, id",
                      "SELECT timestamp, id, topic_id FROM messages NOT INDEXED"):
            try:
                return sorted(self._db.execute(query).fetchall())
            except _SQL_ERRORS:
                continue
        return self._probe_rows()

    def _probe_rows(self) -> list[tuple[int, int, int]]:
        rows, bad, misses, row_id = [], [], 0, 1
        while misses < _MISSES_BEFORE_STOP:
            try:
                found = self._db.execute("SELECT timestamp, topic_id FROM messages WHERE id = ?",
                                         (row_id,)).fetchone()
            except _SQL_ERRORS as err:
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
                reason = reasons.get(start, "message rows missing (table damaged)")
                if row + 1 == row_id:
                    reason += f"; no row readable after id {start - 1}, the end is a guess"
                self._damage(start, row + 1, reason)
                start = None
        if not rows:
            raise BagError(f"{self.path}: sqlite3 bag damaged beyond recovery (no message row readable)")
        return sorted(rows)

    def messages(self, topic_ids: set[int] | None, start_ns: int | None = None,
                 ) -> Iterator[tuple[tuple[int, int], int, int, bytes]]:
        """((timestamp, id), topic id, timestamp, data) of each readable row in log-time order,
        those logged at or after ``start_ns`` (all: None)."""
        for timestamp, row_id, tid in self.rows:
            if (topic_ids is not None and tid not in topic_ids
                    or start_ns is not None and timestamp < start_ns):
                continue
            try:
                found = self._db.execute("SELECT data FROM messages WHERE id = ?", (row_id,)).fetchone()
            except _SQL_ERRORS as err:
                self._damage(row_id, row_id + 1, str(err))
                continue
            if found is None or not isinstance(found[0], bytes):
                self._damage(row_id, row_id + 1, "message row lost its data")
                continue
            yield (timestamp, row_id), tid, timestamp, found[0]

    def verify(self) -> None:
        """Read every row and run sqlite's quick_check; what fails goes to ``report``."""
        for _ in self.messages(None):
            pass
        try:
            problems = [row[0] for row in self._db.execute("PRAGMA quick_check(5)")]
        except _SQL_ERRORS as err:
            problems = [str(err)]
        if problems != ["ok"]:
            self._report(Damage(self.path, 0, 0, None, None,
                                f"sqlite: integrity check: {'; '.join(problems)}", "database", RECOVERED))
