"""`ccnext-bag process` over many bags: inputs, the resume manifest, scheduling, progress, summary.

    expand_inputs(items)            bags, bare .mcap/.db3 files, folders holding bags, globs -> bag paths
    output_names(inputs)            input -> OUT_DIR/<name> (refuses two inputs of one name)
    Manifest(OUT_DIR/manifest.jsonl) one JSON line per finished input, appended + fsynced
    run_task(settings, task)        one bag or one time range of it (what every worker runs)
    ProcessPool(jobs, settings)     local worker processes (spawn), one task each at a time
    run_fleet(request, executor)    the driver: skip what the manifest holds, schedule, merge time
                                    ranges, finalise outputs, write the manifest, progress, table

An output is written into ``OUT_DIR/.partial/<name>/`` and renamed to ``OUT_DIR/<name>/`` once it
is closed (metadata.yaml written) and fsynced; only then is its manifest line appended and fsynced.
A driver killed at any moment therefore leaves every input with a manifest line complete; a rerun
skips those (same input size + mtime, or digest with ``verify``, same parameters' hash and weights
digest, output still there with every file of the size recorded, and with ``verify`` of the digest
recorded) and redoes the rest. Workers write only their own output folders and hand back a
``TaskResult``; the driver alone renames and writes the manifest.

Everything the run deletes, renames or writes is inside the folder it owns (OUT_DIR, or for one bag
to ``-o OUT`` the ``.partial`` folder beside OUT and OUT itself): ``check_owned`` refuses a path
there that is, or lies below, a symbolic link, before the run and again before each delete.
The manifest is read with bounds (file size, line length, nesting depth); a line that is not an
entry is ignored with a warning naming the file and line, so its input is processed again.

No ROS import at module level (bag_process is imported by the workers when they run a task), so the
pure parts (inputs, manifest, progress, table) are testable without ROS.
"""

from __future__ import annotations

import contextlib
import glob
import hashlib
import io
import json
import os
import shutil
import signal
import stat
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from ccnext_core.bags.io import BagReader, StereoTopics, detect_stereo_topics
from ccnext_core.cli import printable
from ccnext_core.errors import BagError, CCNeXtError
from ccnext_core.paths import check_not_symlink, kind_of, read_regular_file

from .ranges import SplitError, TimeWindow, check_split_seconds, merge_ranges, split_refusal, split_windows
from .signals import StopRequest

MANIFEST_NAME = "manifest.jsonl"
PARTIAL_DIR = ".partial"
BAG_SUFFIXES = (".mcap", ".db3")
_GLOB_CHARS = "*?["
# parameters that do not change what is computed (max_batch: batched ccnext within 1e-5 px of unbatched,
# like num_threads a matter of float rounding; left out, a manifest written before max_batch still resumes)
_EXECUTION_ONLY = ("num_threads", "max_batch")
_STOP_WAIT_S = 30.0                  # how long a stop waits for in-flight tasks to close their outputs
# Manifest bounds: an entry line is ~1 KB (two output files); these leave room for 10^5 inputs.
MANIFEST_MAX_BYTES = 256 << 20
MANIFEST_MAX_LINE = 64 << 10
MANIFEST_MAX_DEPTH = 4               # {"files": {name: [size, digest]}} is 3 deep
_PROBLEMS_SHOWN = 5                  # manifest lines warned about one by one
_LINE_LIMIT = 1000                   # characters of a printed line holding text from a file


class FleetError(CCNeXtError):
    """The fleet run cannot start (a user mistake in its inputs or options)."""


class OutputPathError(FleetError):
    """A path the run would delete, rename or write is, or lies below, a symbolic link."""


def check_owned(root: Path, path: Path, what: str = "output path") -> Path:
    """``path`` (below ``root``) if none of the components below ``root`` down to it is a symbolic
    link (absent ones are fine); else OutputPathError naming the link. ``root`` itself is the
    caller's to check (OUT_DIR is refused as a link; a single bag's parent folder is the user's).

    A delete or rename through such a link would touch a folder outside the output (a symlinked
    ``.partial`` made the cleanup remove a folder elsewhere)."""
    current = root
    for part in path.relative_to(root).parts:
        current = current / part
        check_not_symlink(current, what, OutputPathError)
    return path


# ---------------------------------------------------------------------------------------------
# Inputs

def is_bag(path: Path) -> bool:
    """A bare .mcap/.db3 file, or a rosbag2 folder: metadata.yaml in it, or (a recorder that died
    before writing it) storage files named after the folder (``<name>_0.mcap``, ``<name>.mcap``).
    A folder of other .mcap/.db3 files holds separate bags."""
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    if not path.is_dir():
        return False
    if (path / "metadata.yaml").is_file():
        return True
    storage = [c for c in path.iterdir() if c.suffix in BAG_SUFFIXES and c.is_file()]
    return bool(storage) and all(c.stem.startswith(path.name) for c in storage)


def _bags_below(folder: Path, exclude: Path | None, seen: set[Path] | None = None) -> list[Path]:
    """The bags inside ``folder`` (any depth, hidden folders and ``exclude`` skipped), sorted.

    Each real folder is searched once: a symbolic link back up the tree (``up -> ..``) would
    otherwise be followed 40 levels deep, twice as often for each such link."""
    seen = set() if seen is None else seen
    seen.add(folder.resolve())
    found = []
    for child in sorted(folder.iterdir()):
        if child.name.startswith(".") or exclude is not None and child.resolve() == exclude:
            continue
        if is_bag(child):
            found.append(child)
        elif child.is_dir() and child.resolve() not in seen:
            found.extend(_bags_below(child, exclude, seen))
    return found


def _glob(pattern: str) -> list[Path]:
    """The paths a quoted glob matches, sorted; ``**`` as a whole component matches any number of
    folders (none too), as in a shell with globstar. ``glob.glob`` without ``recursive`` took it for
    ``*`` (one folder exactly), and with it follows symbolic links to folders (a loop back up runs
    40 levels deep); pathlib's ``**`` does not enter them."""
    if "**" not in pattern:
        return [Path(p) for p in sorted(glob.glob(pattern))]
    parts = Path(pattern).parts
    first = next(i for i, part in enumerate(parts) if any(c in part for c in _GLOB_CHARS))
    base = Path(*parts[:first]) if first else Path(".")
    try:
        found = sorted(base.glob(str(Path(*parts[first:]))))
    except ValueError:   # pathlib refuses '**' inside a component (a**b): glob's reading of it
        return [Path(p) for p in sorted(glob.glob(pattern))]
    if any(part.startswith(".") for part in parts[first:]):
        return found   # a hidden name the pattern spells out
    # like the shell (dotglob off), and unlike pathlib: no hidden folder or file, so a run's own
    # OUT_DIR/.partial/ is never taken for input
    return [p for p in found if not any(part.startswith(".") for part in p.relative_to(base).parts)]


def expand_inputs(items: Sequence[str], exclude: str | Path | None = None) -> list[Path]:
    """Bag paths of the command line's inputs, in order, each once.

    An item is a bag (rosbag2 folder, .mcap or .db3 file), a folder holding bags (searched at any
    depth; ``exclude``, the output folder, is left out) or a glob (quoted, so the shell did not
    expand it). Raises FleetError for an item that is none of these.
    """
    excluded = Path(exclude).resolve() if exclude is not None else None
    found: list[Path] = []
    for item in items:
        path = Path(item)
        if path.exists():
            matches = [path]
        elif any(c in item for c in _GLOB_CHARS):
            # the output folder left out, as a folder input leaves it out ('day2/**/*.mcap' -o day2/depth)
            matches = [m for m in _glob(item) if excluded is None or not (
                m.resolve() == excluded or excluded in m.resolve().parents)]
            if not matches:
                raise FleetError(f"{item}: no file or folder matches this pattern")
        else:
            raise FleetError(f"{item}: no such bag, folder or file")
        for match in matches:
            if is_bag(match):
                found.append(match)
            elif match.is_dir():
                below = _bags_below(match, excluded)
                if not below and len(matches) == 1:
                    raise FleetError(f"{item}: no bag in this folder (rosbag2 folders, .mcap or .db3 files)")
                found.extend(below)
            elif len(matches) == 1:
                raise FleetError(f"{item}: not a bag (expected a rosbag2 folder or a .mcap/.db3 file)")
    unique, seen = [], set()
    for path in found:
        key = path.resolve()
        if key not in seen:
            seen.add(key)
            unique.append(path)
    return unique


def input_name(path: Path) -> str:
    """The output folder name of an input: the bag folder's name or the file's stem."""
    return path.stem if path.is_file() else path.resolve().name


def check_outside_inputs(out: Path, inputs: Iterable[Path]) -> None:
    """FleetError when ``out`` is an input bag folder or lies inside one: the output would change the
    input (a fleet input then never matches its manifest line) and the run write into the user's bag."""
    where = out.resolve()
    for path in inputs:
        bag = path.resolve()
        if path.is_dir() and (where == bag or bag in where.parents):
            raise FleetError(f"{out}: inside the input bag {path}; write the output elsewhere")


def output_names(inputs: Iterable[Path]) -> dict[Path, str]:
    """input -> name of its folder in OUT_DIR; raises FleetError when two inputs share a name."""
    names: dict[str, Path] = {}
    for path in inputs:
        name = input_name(path)
        if name in (PARTIAL_DIR, MANIFEST_NAME):   # its output would replace the run's own folder or file
            raise FleetError(f"{path}: its output folder would be OUT_DIR/{name}, which the run uses itself; "
                             "rename the input or process it on its own")
        if name in names:
            raise FleetError(f"{names[name]} and {path} would both be written to {name}/; process them "
                             "into different output folders or rename one")
        names[name] = path
    return {path: name for name, path in names.items()}


# ---------------------------------------------------------------------------------------------
# Identity, parameters' hash, weights digest, manifest

def _storage_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    return sorted(p for p in path.rglob("*") if p.is_file())


def digest_files(root: Path) -> str:
    """sha256 over the files of a file or folder (relative names and contents, sorted)."""
    sha = hashlib.sha256()
    for file in _storage_files(root):
        sha.update(str(file.relative_to(root) if root.is_dir() else file.name).encode() + b"\0")
        with file.open("rb") as f:
            for block in iter(lambda f=f: f.read(1 << 20), b""):
                sha.update(block)
    return sha.hexdigest()


@dataclass(frozen=True)
class InputIdentity:
    """What says an input is unchanged: total size (bytes), newest mtime (ns), optional sha256."""

    size: int
    mtime_ns: int
    digest: str | None = None


def input_identity(path: Path, verify: bool = False) -> InputIdentity:
    files = _storage_files(path)
    stats = [f.stat() for f in files]
    return InputIdentity(sum(s.st_size for s in stats), max((s.st_mtime_ns for s in stats), default=0),
                         digest_files(path) if verify else None)


def weights_digest(weights: str) -> str:
    """sha256 of the weights file or folder; "" without weights (sgbm)."""
    return digest_files(Path(weights)) if weights else ""


@dataclass(frozen=True)
class FleetSettings:
    """Everything a worker needs to process a bag, picklable: the full parameter values (params
    file, --param and options merged; weights path included), input topics, outputs and threads."""

    values: dict[str, Any]
    topics: tuple[str, str, str, str] | None = None
    outputs: tuple[str, ...] = ("depth", "disparity", "points")   # the OutputSelection flags that are set
    include_input: bool = False
    output_ns: str | None = None
    strict: bool = False
    threads: int = 0        # per task; 0 leaves the libraries' default
    rigs: Any = None        # --rigs: None, "auto" or a tuple of rig names (process.bag_rigs)
    rig_values: dict[str, dict[str, Any]] | None = None   # each rig's overrides (params file `<rig>:`)

    def selection(self) -> Any:
        """The OutputSelection these settings ask for."""
        from ccnext_ros.processor import OutputSelection

        flags = OutputSelection.__dataclass_fields__
        return OutputSelection(**{name: name in self.outputs for name in flags})

    def worker_values(self) -> dict[str, Any]:
        """The values a worker builds its config from: num_threads set to ``threads`` when given."""
        return {**self.values, "num_threads": self.threads} if self.threads > 0 else dict(self.values)

    def params_hash(self) -> str:
        """sha256 of what decides the outputs (not the weights path: ``weights_digest`` covers it,
        nor the thread count)."""
        values = {k: v for k, v in self.values.items() if k not in _EXECUTION_ONLY and k != "weights"}
        described = {"values": values, "topics": self.topics, "outputs": self.outputs,
                     "include_input": self.include_input, "output_ns": self.output_ns, "strict": self.strict}
        if self.rigs is not None:   # only then: the hashes of runs without rigs stay what they were
            described.update(rigs=self.rigs, rig_values=self.rig_values or {})
        return hashlib.sha256(json.dumps(described, sort_keys=True, default=str).encode()).hexdigest()


@dataclass(frozen=True)
class ManifestEntry:
    """One finished input (a line of manifest.jsonl)."""

    input: str
    size: int
    mtime_ns: int
    digest: str | None
    params_hash: str
    weights_digest: str
    pairs_in: int
    pairs_out: int
    output: str
    seconds: float = 0.0
    files: dict[str, list] | None = None   # output file (relative) -> [size bytes, sha256]

    def matches(self, identity: InputIdentity, params_hash: str, weights: str) -> bool:
        same_input = (self.digest == identity.digest if identity.digest is not None
                      else (self.size, self.mtime_ns) == (identity.size, identity.mtime_ns))
        return same_input and self.params_hash == params_hash and self.weights_digest == weights


def output_complete(path: Path) -> bool:
    """A closed output bag: metadata.yaml is written last (after the MCAP summary and footer), and
    every file it lists is there."""
    from ccnext_core.bags.metadata import listed_files

    names = listed_files(path)
    return bool(names) and all((path / name).is_file() for name in names)


def _sha256_file(path: Path) -> str:
    sha = hashlib.sha256()
    fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | getattr(os, "O_CLOEXEC", 0))
    with os.fdopen(fd, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            sha.update(block)
    return sha.hexdigest()


def output_files(path: Path) -> dict[str, list]:
    """Every file of the output folder ``path``: relative name -> [size bytes, sha256] (for the
    manifest, so that a resume can tell a complete output from a damaged one)."""
    files = {}
    for file in sorted(path.rglob("*")):
        if file.is_symlink() or not file.is_file():
            continue
        files[file.relative_to(path).as_posix()] = [file.lstat().st_size, _sha256_file(file)]
    return files


def output_intact(path: Path, files: dict[str, list] | None, verify: bool = False) -> bool:
    """Whether the output folder ``path`` still holds every file ``files`` records (a manifest
    entry's) with its size, and with ``verify`` its sha256 too; False without a record (a manifest
    written before outputs were recorded: the input is processed again)."""
    if not files:
        return False
    for name, (size, digest) in files.items():   # metadata.yaml among them: checked before it is read
        file = path / name
        try:
            info = file.lstat()
            if not stat.S_ISREG(info.st_mode) or info.st_size != size:
                return False
            if verify and _sha256_file(file) != digest:
                return False
        except OSError:   # gone, unreadable: not the output recorded
            return False
    from ccnext_core.bags.metadata import listed_files

    # an edited manifest that leaves a storage file out would let a truncated one pass unchecked
    if not set(listed_files(path) or ()) <= set(files):
        return False
    return output_complete(path)


# field -> the JSON types it may have in a manifest line
_ENTRY_TYPES: dict[str, tuple[type, ...]] = {
    "input": (str,), "size": (int,), "mtime_ns": (int,), "digest": (str, type(None)),
    "params_hash": (str,), "weights_digest": (str,), "pairs_in": (int,), "pairs_out": (int,),
    "output": (str,), "seconds": (int, float), "files": (dict, type(None))}


def json_depth(text: str, limit: int) -> int:
    """Nesting depth of the JSON ``text`` ([ and { outside strings), counted up to ``limit`` + 1
    only: a check before ``json.loads``, whose recursion a deep line would exhaust."""
    depth = deepest = 0
    in_string = escaped = False
    for char in text:
        if in_string:
            if escaped:
                escaped = False
            elif char == "\\":
                escaped = True
            elif char == '"':
                in_string = False
        elif char == '"':
            in_string = True
        elif char in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    break
        elif char in "]}":
            depth -= 1
    return deepest


def parse_entry(line: bytes) -> ManifestEntry:
    """One manifest line -> ManifestEntry; ValueError saying what is wrong (never the value)."""
    if len(line) > MANIFEST_MAX_LINE:
        raise ValueError(f"{len(line)} bytes, longer than the {MANIFEST_MAX_LINE} allowed")
    try:
        text = line.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"not valid UTF-8 (byte {err.start})") from err
    if json_depth(text, MANIFEST_MAX_DEPTH) > MANIFEST_MAX_DEPTH:
        raise ValueError(f"nested deeper than {MANIFEST_MAX_DEPTH} levels")
    try:
        value = json.loads(text)
    except ValueError as err:   # json.JSONDecodeError: its message gives the position, not the text
        raise ValueError(f"not a complete JSON line ({err.msg} at column {err.colno})") from err
    if not isinstance(value, dict):
        raise ValueError(f"a JSON {type(value).__name__}, not an object")
    missing = [name for name in ManifestEntry.__dataclass_fields__ if name not in value
               and name not in ("seconds", "files")]
    if missing:
        raise ValueError(f"no {', '.join(missing)}")
    for name, item in value.items():
        if name not in _ENTRY_TYPES:
            raise ValueError(f"unknown field {printable(name, 40)}")
        if not isinstance(item, _ENTRY_TYPES[name]) or isinstance(item, bool):
            raise ValueError(f"{name} is a JSON {type(item).__name__}")
    files = value.get("files")
    if files is not None and not all(
            isinstance(rec, list) and len(rec) == 2 and isinstance(rec[0], int) and isinstance(rec[1], str)
            for rec in files.values()):
        raise ValueError("files is not a table of [size, sha256]")
    return ManifestEntry(**value)


class Manifest:
    """OUT_DIR/manifest.jsonl: read once, appended one complete line at a time (O_APPEND, fsync).

    ``problems``: after ``entries``, one line for each of the first manifest lines that were ignored
    (line number and why; never its content); ``ignored``: how many were ignored in all."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.problems: list[str] = []
        self.ignored = 0

    def entries(self) -> dict[str, ManifestEntry]:
        """input (absolute path) -> its last entry. A line that is not an entry (torn by a crash
        mid-write, too long, too deep, not UTF-8, wrong fields) is ignored and said in ``problems``;
        FleetError naming the file when it cannot be read at all (not a regular file, too big)."""
        found: dict[str, ManifestEntry] = {}
        self.problems, self.ignored = [], 0
        if not os.path.lexists(self.path):
            return found
        data = read_regular_file(self.path, "manifest", FleetError, max_bytes=MANIFEST_MAX_BYTES)
        # lines one at a time and only the first problems kept: 10 MB of "x\n" lines took 1 GB as a
        # list of lines and one message each (the 256 MiB allowed would have taken some 26 GB)
        for number, line in enumerate(io.BytesIO(data), start=1):
            line = line.rstrip(b"\n")
            if not line.strip():
                continue
            try:
                entry = parse_entry(line)
            except ValueError as err:
                self.ignored += 1
                if len(self.problems) < _PROBLEMS_SHOWN:
                    self.problems.append(f"{self.path} line {number}: {err}; ignored (its input is "
                                         "processed again)")
                continue
            found[entry.input] = entry
        return found

    def append(self, entry: ManifestEntry) -> None:
        """Append ``entry`` as one line and fsync; OutputPathError for a manifest that is a symbolic
        link or not a regular file (refused, not written through), FleetError when the write fails
        (full disk: the output is in place, the rerun processes its input again)."""
        line = (json.dumps(asdict(entry), sort_keys=True) + "\n").encode("utf-8")
        try:   # O_NOFOLLOW: a symlink is refused; O_NONBLOCK: a FIFO does not block the driver
            fd = os.open(self.path, os.O_RDWR | os.O_APPEND | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK
                         | getattr(os, "O_CLOEXEC", 0), 0o644)
        except OSError as err:
            raise OutputPathError(f"manifest {self.path} cannot be written: {err.strerror or err}") from err
        try:
            info = os.fstat(fd)
            if not stat.S_ISREG(info.st_mode):
                raise OutputPathError(f"manifest {self.path} is {kind_of(info.st_mode)}, not a regular file")
            if info.st_size > 0 and os.pread(fd, 1, info.st_size - 1) != b"\n":
                os.write(fd, b"\n")   # a torn line from a crash stays a line of its own
            os.write(fd, line)
            os.fsync(fd)
        except OSError as err:
            raise FleetError(f"manifest {self.path}: cannot append the line of {entry.output}: "
                             f"{err.strerror or err}; that output is complete but not listed, so the next "
                             "run processes its input again") from err
        finally:
            os.close(fd)


def _fsync_tree(path: Path) -> None:
    """fsync every file of ``path`` and the folder itself (a power loss keeps a renamed output)."""
    for file in [*path.rglob("*"), path]:
        flags = os.O_RDONLY | (os.O_DIRECTORY if file.is_dir() else 0)
        fd = os.open(file, flags)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# ---------------------------------------------------------------------------------------------
# Tasks (what a worker runs)

@dataclass(frozen=True)
class FleetTask:
    """One bag, or one time range of it, written to ``out`` (a partial folder below ``root``, the
    folder the run owns: no component from there down may be a symbolic link)."""

    input: str
    name: str
    out: str
    window: TimeWindow | None = None
    ranges: int = 1
    root: str = ""


@dataclass
class TaskResult:
    """What a task hands back. error: one line, None when the task succeeded. interrupted: the
    task stopped at a signal. kept: ``out`` holds a usable (closed) bag despite the error."""

    task: FleetTask
    pairs: int = 0
    pairs_formed: int = 0
    images: int = 0
    seconds: float = 0.0
    error: str | None = None
    interrupted: bool = False
    kept: bool = False
    warnings: list[str] = field(default_factory=list)
    worker: str = ""


_BACKENDS: dict[str, Any] = {}   # per worker process: config values -> built backend (weights loaded once)


def _backend(config: Any, values: dict[str, Any]) -> Any:
    from ccnext_core.runtime.backend import make_backend

    key = json.dumps(values, sort_keys=True, default=str)
    if key not in _BACKENDS:
        _BACKENDS.clear()
        _BACKENDS[key] = make_backend(config.backend)
    return _BACKENDS[key]


def run_task(settings: FleetSettings, task: FleetTask, stop: StopRequest | None = None) -> TaskResult:
    """Process one task into ``task.out`` (replaced if a crashed run left it); never raises for a bad
    bag: the error comes back in the result, and stderr lines (warnings) in ``result.warnings``."""
    from ccnext_ros.params import build_config, rig_config

    from .process import process_bag

    result = TaskResult(task, worker=f"{os.uname().nodename}:{os.getpid()}")
    out = Path(task.out)
    captured = io.StringIO()
    start = time.perf_counter()
    try:
        if task.root:
            check_owned(Path(task.root), out)
        if os.path.lexists(out):
            shutil.rmtree(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        with contextlib.redirect_stderr(captured):
            values = settings.worker_values()
            config = build_config(values)
            backend = _backend(config, values)
            topics = StereoTopics(*settings.topics) if settings.topics else None
            rig_configs = {rig: rig_config(values, own, rig)
                           for rig, own in (settings.rig_values or {}).items() if own}
            summary = process_bag(task.input, out, config, topics, settings.selection(),
                                  include_input=settings.include_input, output_ns=settings.output_ns,
                                  backend=backend, progress=False, strict=settings.strict, stop=stop,
                                  window=task.window, rigs=settings.rigs, rig_configs=rig_configs)
        result.pairs, result.pairs_formed, result.images = summary.pairs, summary.pairs_formed, summary.images
        if summary.interrupted:
            result.interrupted, result.error = True, f"interrupted by {summary.interrupted}"
        elif summary.skipped:
            result.error = (f"skipped {len(summary.skipped)} damaged piece"
                            f"{'s' * (len(summary.skipped) != 1)}; the output holds the {summary.pairs} "
                            "intact pairs")
            result.kept = summary.pairs > 0
        elif summary.damage:
            result.error = f"{summary.damage}; the output holds the {summary.pairs} pairs before it"
            result.kept = summary.pairs > 0
    except BagError as err:
        cause = _os_cause(err)
        if cause is not None and str(out) in str(err):   # the output could not be written
            result.error = write_failure(out, cause)
        else:
            result.error = _first_line(err)
    except (CCNeXtError, ValueError, OSError) as err:   # TopicError, ParameterError, ...
        result.error = _first_line(err)
    result.seconds = time.perf_counter() - start
    result.warnings = [line for line in captured.getvalue().splitlines() if line.strip()]
    return result


def _os_cause(err: BaseException) -> OSError | None:
    """The OSError behind ``err`` (its chain of causes), if any."""
    while err is not None and not isinstance(err, OSError):
        err = err.__cause__
    return err


def _os_line(err: OSError, path: Path) -> str:
    """``FILE: what went wrong`` of an OSError (the file it names, else ``path``)."""
    return f"{err.filename or path}: {err.strerror or type(err).__name__}"


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


def write_failure(path: Path, err: OSError) -> str:
    """The error line of an output that could not be written (full disk, I/O error): the
    unfinished output is removed by the driver, so the advice is to free space and rerun, which
    skips the inputs finished before (not to reindex a folder that is gone)."""
    return (f"{path}: cannot write the output: {err.strerror or err}; the unfinished output is removed, "
            "nothing else is touched: free space and run the same command again (finished inputs are "
            "skipped)")


# ---------------------------------------------------------------------------------------------
# Local worker processes

def _watch_parent(parent_pid: int, stop: StopRequest) -> None:
    """Stop the worker's task when the driver is gone (killed: its pipe may never close)."""
    while os.getppid() == parent_pid:
        time.sleep(0.5)
    if not stop.requested:
        stop.signum = signal.SIGTERM


def warm_up(settings: FleetSettings) -> None:
    """Import the pipeline and build the backend (weights loaded) before the first task, so a
    worker's start-up overlaps the driver's planning and is not billed to a bag."""
    from ccnext_ros.params import ParameterError, build_config

    values = settings.worker_values()
    try:
        _backend(build_config(values), values)
    except (CCNeXtError, ParameterError, ValueError, OSError):
        pass   # the first task reports it


def _worker_main(conn: Any, settings: FleetSettings, parent_pid: int) -> None:
    stop = StopRequest().install()
    threading.Thread(target=_watch_parent, args=(parent_pid, stop), daemon=True).start()
    warm_up(settings)
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError, KeyboardInterrupt):
            return
        if task is None:
            return
        try:
            result = run_task(settings, task, stop)
        except KeyboardInterrupt:   # a second signal
            result = TaskResult(task, error="interrupted", interrupted=True)
        try:
            conn.send(result)
        except (OSError, ValueError):
            return


@dataclass
class _Worker:
    process: Any
    conn: Any
    task: FleetTask | None = None


class ProcessPool:
    """Up to ``jobs`` worker processes (multiprocessing spawn), each running one task at a time.

    A worker is started when a task finds none idle, so there are never more workers than tasks;
    ``fit(tasks)`` lowers ``jobs`` to the number of tasks planned. Each worker sets OMP_NUM_THREADS
    and the config's num_threads to ``settings.threads``. A worker that dies (killed, out of
    memory) fails only its own task; the next task starts a new one.
    """

    def __init__(self, jobs: int, settings: FleetSettings, cores: int | None = None) -> None:
        import multiprocessing

        self._ctx = multiprocessing.get_context("spawn")
        self._settings = settings
        self.jobs = jobs
        self._cores = cores   # given: ``fit`` also warns of oversubscription for the jobs it keeps
        self._workers: list[_Worker] = []

    @property
    def slots(self) -> int:
        return self.jobs - sum(w.task is not None for w in self._workers)

    def fit(self, tasks: int) -> list[str]:
        """Start no more workers than ``tasks``: a note saying so when that is fewer than ``jobs``
        (and, with ``cores``, the oversubscription warning for what is left, if any)."""
        if tasks >= self.jobs:
            lines = []
        else:
            asked, self.jobs = self.jobs, max(tasks, 1)
            lines = [f"note: --jobs {asked}: {tasks} task{'s' * (tasks != 1)} to run, so at most "
                     f"{self.jobs} worker process{'es' * (self.jobs != 1)}"]
        if self._cores is not None:
            warning = thread_plan(self.jobs, self._settings.threads, self._cores)[2]
            lines += [f"warning: {warning}"] if warning else []
        return lines

    def _start(self) -> _Worker:
        parent, child = self._ctx.Pipe()
        saved = os.environ.get("OMP_NUM_THREADS")
        if self._settings.threads > 0:
            os.environ["OMP_NUM_THREADS"] = str(self._settings.threads)
        try:
            process = self._ctx.Process(target=_worker_main, args=(child, self._settings, os.getpid()),
                                        daemon=True)
            process.start()
        finally:
            if saved is None:
                os.environ.pop("OMP_NUM_THREADS", None)
            else:
                os.environ["OMP_NUM_THREADS"] = saved
        child.close()
        return _Worker(process, parent)

    def submit(self, task: FleetTask) -> None:
        worker = next((w for w in self._workers if w.task is None), None)
        if worker is None:
            worker = self._start()
            self._workers.append(worker)
        worker.conn.send(task)
        worker.task = task

    def wait(self, timeout: float) -> list[TaskResult]:
        from multiprocessing.connection import wait

        busy = [w for w in self._workers if w.task is not None]
        if not busy:
            time.sleep(timeout)
            return []
        ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout))
        results = []
        for worker in busy:
            if worker.conn not in ready and worker.process.sentinel not in ready:
                continue
            try:
                results.append(worker.conn.recv())
                worker.task = None
                continue
            except (EOFError, OSError):
                pass
            worker.process.join(1.0)
            code = worker.process.exitcode
            died = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
            results.append(TaskResult(worker.task, error=f"worker process died ({died})"))
            self._workers.remove(worker)   # the next task starts a new one
        return results

    def stop(self) -> None:
        for worker in self._workers:
            if worker.task is not None and worker.process.is_alive():
                os.kill(worker.process.pid, signal.SIGTERM)

    def close(self) -> None:
        for worker in self._workers:
            with contextlib.suppress(OSError, ValueError):
                worker.conn.send(None)
        for worker in self._workers:
            worker.process.join(5.0)
            if worker.process.is_alive():
                worker.process.kill()
                worker.process.join()


class InlineExecutor:
    """Runs each task in the driver process itself (``--jobs 1``): no start-up cost."""

    def __init__(self, settings: FleetSettings, stop: StopRequest) -> None:
        self._settings, self._stop = settings, stop
        self._pending: list[FleetTask] = []

    @property
    def slots(self) -> int:
        return 0 if self._pending else 1

    def submit(self, task: FleetTask) -> None:
        self._pending.append(task)

    def wait(self, timeout: float) -> list[TaskResult]:
        done = [run_task(self._settings, task, self._stop) for task in self._pending]
        self._pending.clear()
        return done

    def stop(self) -> None:
        pass   # run_task polls the same StopRequest

    def close(self) -> None:
        pass


# ---------------------------------------------------------------------------------------------
# Progress and summary

def _duration(seconds: float) -> str:
    seconds = max(int(round(seconds)), 0)
    hours, rest = divmod(seconds, 3600)
    return f"{hours}:{rest // 60:02d}:{rest % 60:02d}" if hours else f"{rest // 60}:{rest % 60:02d}"


def progress_line(done: int, total: int, pairs: int, pairs_expected: int, elapsed_s: float) -> str:
    """``3/9 inputs, 120 pairs, 4.20 pairs/s, ETA 1:25``; ETA from the pairs still expected at the
    rate so far ("ETA --" before the first pair)."""
    rate = pairs / elapsed_s if elapsed_s > 0 else 0.0
    remaining = max(pairs_expected - pairs, 0)
    eta = _duration(remaining / rate) if rate > 0 else "--"
    return f"{done}/{total} inputs, {pairs} pairs, {rate:.2f} pairs/s, ETA {eta}"


class FleetProgress:
    """One overall line on stderr: redrawn in place on a terminal, printed every ``interval_s``
    otherwise (CI, logs)."""

    def __init__(self, total: int, pairs_expected: int, enabled: bool, interval_s: float = 10.0,
                 tty: bool | None = None) -> None:
        self.total, self.pairs_expected, self.enabled = total, pairs_expected, enabled
        self.interval_s = interval_s
        self.tty = sys.stderr.isatty() if tty is None else tty
        self.start = time.perf_counter()
        self._printed_at = self.start
        self._drawn = False

    def update(self, done: int, pairs: int, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.perf_counter()
        text = progress_line(done, self.total, pairs, self.pairs_expected, now - self.start)
        if self.tty:
            print("\r" + text + "\x1b[K", end="", file=sys.stderr, flush=True)
            self._drawn = True
        elif force or now - self._printed_at >= self.interval_s:
            self._printed_at = now
            print("progress: " + text, file=sys.stderr, flush=True)

    def note(self, text: str) -> None:
        """A line of its own (a warning) without garbling the redrawn progress line."""
        if self._drawn:
            print("\r\x1b[K", end="", file=sys.stderr)
        print(text, file=sys.stderr, flush=True)

    def finish(self) -> None:
        if self.enabled and self._drawn:
            print(file=sys.stderr, flush=True)


@dataclass
class InputReport:
    """One input's line of the final table. status: ok, skipped (manifest), failed, interrupted."""

    path: Path
    name: str
    output: Path
    status: str = "pending"
    pairs: int = 0
    pairs_formed: int = 0
    seconds: float = 0.0
    error: str | None = None
    expected_pairs: int = 0
    results: list[TaskResult] = field(default_factory=list)
    tasks: int = 1


def summary_table(reports: Sequence[InputReport]) -> list[str]:
    """input, pairs, seconds, status: one row per input, then a total row."""
    names = [printable(r.name) for r in reports]   # file names: escaped like any text from the disk
    width = max([len("input")] + [len(name) for name in names])
    lines = [f"{'input':<{width}}  {'pairs':>7}  {'seconds':>8}  status"]
    for r, name in zip(reports, names, strict=True):
        lines.append(f"{name:<{width}}  {r.pairs:>7}  {r.seconds:>8.1f}  {r.status}")
    counts: dict[str, int] = {}
    for r in reports:
        counts[r.status] = counts.get(r.status, 0) + 1
    lines.append(f"{len(reports)} inputs: " + ", ".join(f"{n} {s}" for s, n in counts.items()))
    return lines


# ---------------------------------------------------------------------------------------------
# The driver

@dataclass(frozen=True)
class FleetRequest:
    """One fleet run. outputs: input -> its final output folder. manifest: None for a single bag
    written to -o (no resume there, as before). split_seconds: 0 = whole bags."""

    inputs: tuple[Path, ...]
    outputs: dict[Path, Path]
    settings: FleetSettings
    manifest: Path | None
    split_seconds: float = 0.0
    verify: bool = False
    progress: bool = True
    progress_interval_s: float = 10.0
    root: Path | None = None   # the folder the run owns (OUT_DIR; for one bag OUT's parent)


@dataclass
class FleetOutcome:
    reports: list[InputReport]
    interrupted: bool = False

    @property
    def failed(self) -> list[InputReport]:
        return [r for r in self.reports if r.status not in ("ok", "skipped")]


def _partial(output: Path) -> Path:
    """Where an output is written before its rename: beside it under .partial/, same final name
    (the MCAP file is named after its folder)."""
    return output.parent / PARTIAL_DIR / output.name


def _ranges(output: Path) -> Path:
    """Where the time ranges of a split input are written before they are merged."""
    return output.parent / PARTIAL_DIR / (output.name + ".ranges")


def _expected_pairs(reader: BagReader, settings: FleetSettings) -> int:
    try:
        left = settings.topics[0] if settings.topics else detect_stereo_topics(reader).left_image
    except CCNeXtError:
        return 0
    return next((t.count for t in reader.topics if t.topic == left), 0)


def _root(request: FleetRequest, output: Path) -> Path:
    return request.root if request.root is not None else output.parent


def owned_paths(output: Path) -> list[tuple[Path, str]]:
    """What the run may delete, rename or write for one input: (path, what) for the error line."""
    return [(output.parent / PARTIAL_DIR, "partial folder"), (output, "output folder"),
            (_partial(output), "partial output"), (_ranges(output), "partial ranges folder")]


def _plan(report: InputReport, request: FleetRequest) -> list[FleetTask]:
    """The tasks of one input (raises CCNeXtError for an unreadable bag)."""
    root = _root(request, report.output)
    partial, ranges = _partial(report.output), _ranges(report.output)
    _remove(root, partial, ranges)
    with BagReader(report.path) as reader:
        report.expected_pairs = _expected_pairs(reader, request.settings)
        windows = (split_windows(reader.start_ns, reader.end_ns, request.split_seconds)
                   if request.split_seconds > 0 and reader.message_count else [])
    if len(windows) <= 1:
        return [FleetTask(str(report.path), report.name, str(partial), root=str(root))]
    return [FleetTask(str(report.path), report.name, str(ranges / f"{w.index:04d}"), w, len(windows),
                      root=str(root)) for w in windows]


def _declared_topics(settings: FleetSettings, ns_topics: dict[str, str]) -> list[tuple[str, str]]:
    from .process import OUTPUT_TYPES, output_selected

    selection = settings.selection()
    return [(ns_topics[name], msgtype) for name, msgtype in OUTPUT_TYPES.items()
            if output_selected(name, selection)]


def _rig_declared_topics(settings: FleetSettings, bag: Path) -> list[tuple[str, str]]:
    """What a serial --rigs run declares first: each selected rig's outputs, rig by rig."""
    from ccnext_ros.params import build_config

    from .process import OUTPUT_TYPES, bag_rigs

    with BagReader(bag) as reader:
        rigs = bag_rigs(reader, settings.rigs, build_config(settings.values), output_ns=settings.output_ns)
    declared = []
    for rig in rigs:
        declared += _declared_topics(settings, {name: f"{rig.output_ns}/{name}" for name in OUTPUT_TYPES})
    return declared


def _range_topics(part: Path) -> dict[str, str]:
    """The output topic names a range run declared (its namespace), read back from its bag."""
    from .process import OUTPUT_TYPES

    with BagReader(part) as reader:
        names = [t.topic for t in reader.topics]
    found = {}
    for name in OUTPUT_TYPES:
        match = [t for t in names if t.endswith("/" + name)]
        if match:
            found[name] = min(match, key=len)
    return found


def _finalise(report: InputReport, request: FleetRequest, manifest: Manifest | None,
              identity: InputIdentity | None, weights: str) -> None:
    """All tasks of an input are back: merge ranges, rename, fsync, manifest line; sets status.
    A failure of these steps (full disk, a symlink planted meanwhile) fails this input only, with
    its unfinished output removed."""
    root = _root(request, report.output)
    partial, ranges = _partial(report.output), _ranges(report.output)
    try:
        _finish(report, request, manifest, identity, weights, root)
    except (CCNeXtError, OSError) as err:
        report.status = "failed"
        if isinstance(err, FleetError):   # a symlink planted meanwhile, the manifest line
            report.error = _first_line(err)
        else:
            cause = _os_cause(err)
            report.error = write_failure(partial, cause) if cause is not None else _first_line(err)
        with contextlib.suppress(CCNeXtError, OSError):
            _remove(root, partial, ranges)


def _finish(report: InputReport, request: FleetRequest, manifest: Manifest | None,
            identity: InputIdentity | None, weights: str, root: Path) -> None:
    results = sorted(report.results, key=lambda r: r.task.window.index if r.task.window else 0)
    report.pairs = sum(r.pairs for r in results)
    report.pairs_formed = sum(r.pairs_formed for r in results)
    report.seconds = sum(r.seconds for r in results)
    partial, ranges = _partial(report.output), _ranges(report.output)
    errors = [r for r in results if r.error]
    if any(r.interrupted for r in results):
        report.status, report.error = "interrupted", None
        _remove(root, partial, ranges)
        return
    if errors:
        first = errors[0]
        where = f" (range {first.task.window.index + 1}/{first.task.ranges})" if first.task.window else ""
        report.status, report.error = "failed", f"{first.error}{where}"
        if len(results) == 1 and first.kept:
            _publish(root, partial, report.output)
            report.error += f"; kept in {report.output}"
        _remove(root, partial, ranges)
        return
    if report.pairs == 0:
        images = sum(r.images for r in results)
        report.status = "failed"
        report.error = (f"no stereo pair was processed from {images} images (unpaired or unusable: see "
                        "the warnings above; cameras with their own stamps need --approximate-sync)")
        _remove(root, partial, ranges)
        return
    if len(results) > 1:
        parts = [Path(r.task.out) for r in results]
        check_owned(root, partial)
        declared = (_rig_declared_topics(request.settings, report.path) if request.settings.rigs is not None
                    else _declared_topics(request.settings, _range_topics(parts[0])))
        merge_ranges(parts, partial, declared)
    files = _publish(root, partial, report.output)
    _remove(root, ranges)
    report.status = "ok"
    if manifest is not None and identity is not None:
        manifest.append(ManifestEntry(
            input=str(report.path.resolve()), size=identity.size, mtime_ns=identity.mtime_ns,
            digest=identity.digest, params_hash=request.settings.params_hash(), weights_digest=weights,
            pairs_in=report.pairs_formed, pairs_out=report.pairs, output=str(report.output.resolve()),
            seconds=round(report.seconds, 3), files=files))


def _publish(root: Path, partial: Path, output: Path) -> dict[str, list]:
    """fsync ``partial``, replace ``output`` by it; returns its files' sizes and digests."""
    check_owned(root, partial)
    check_owned(root, output)
    _fsync_tree(partial)
    files = output_files(partial)
    if os.path.lexists(output):
        shutil.rmtree(output)
    os.rename(partial, output)
    _fsync_tree_dir(output.parent)
    return files


def _fsync_tree_dir(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def output_lock(out: Path | None) -> Iterator[None]:
    """Hold an exclusive lock on the output folder ``out`` (flock on the folder itself, let go when
    the run ends, also by SIGKILL); FleetError when another run holds it: two runs on one folder
    remove each other's unfinished outputs. ``None``: nothing to lock (a single bag's -o)."""
    import fcntl

    if out is None:
        yield
        return
    fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY | getattr(os, "O_CLOEXEC", 0))
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError as err:
            raise FleetError(f"{out}: another `ccnext-bag process` is writing this output folder; wait for "
                             "it to end or choose another -o (two runs on one folder would remove each "
                             "other's unfinished outputs)") from err
        except OSError:
            pass   # a filesystem without flock (some NFS mounts): the run goes on unguarded
        yield
    finally:
        os.close(fd)


def _remove(root: Path, *paths: Path) -> None:
    """Delete the folders ``paths`` below ``root``; OutputPathError (nothing deleted) when one of
    them or a folder on the way is a symbolic link."""
    for path in paths:
        check_owned(root, path)
    for path in paths:
        if os.path.lexists(path):
            shutil.rmtree(path, ignore_errors=True)


def run_fleet(request: FleetRequest, executor: Any, stop: StopRequest,
              say: Callable[[str], None] | None = None) -> FleetOutcome:
    """Process every input of ``request`` with ``executor`` (InlineExecutor, ProcessPool, or
    ray_runner.RayExecutor: ``slots``, ``submit``, ``wait``, ``stop``, ``close``)."""
    manifest = Manifest(request.manifest) if request.manifest is not None else None
    done_before = manifest.entries() if manifest is not None else {}
    early = _manifest_notes(manifest.problems, manifest.ignored) if manifest is not None else []
    weights = weights_digest(request.settings.values.get("weights", ""))
    params = request.settings.params_hash()
    reports, identities, queue = [], {}, []
    for path in request.inputs:
        output = request.outputs[path]
        report = InputReport(path, input_name(path), output)
        reports.append(report)
        if stop.requested:   # planning many inputs (digests, opening each bag) takes a while
            report.status = "interrupted"
            continue
        try:   # a file of the input gone or unreadable since it was found fails that input only
            identity = input_identity(path, request.verify)
        except OSError as err:
            report.status, report.error = "failed", _os_line(err, path)
            continue
        identities[path] = identity
        entry = done_before.get(str(path.resolve()))
        if (entry is not None and entry.matches(identity, params, weights)
                and Path(entry.output) == output.resolve() and not output.is_symlink()
                and output_intact(output, entry.files, request.verify)):
            report.status, report.pairs, report.seconds = "skipped", entry.pairs_out, 0.0
            report.pairs_formed = entry.pairs_in
            continue
        try:
            tasks = _plan(report, request)
        except CCNeXtError as err:
            report.status, report.error = "failed", _first_line(err)
            continue
        except OSError as err:
            report.status, report.error = "failed", _os_line(err, path)
            continue
        report.tasks = len(tasks)
        queue.extend(tasks)
    fit = getattr(executor, "fit", None)
    notes = fit(len(queue)) if fit is not None else []
    todo = [r for r in reports if r.status == "pending"]
    progress = FleetProgress(len(todo), sum(r.expected_pairs for r in todo), request.progress,
                             request.progress_interval_s)
    say = say or progress.note
    for line in early + notes:
        say(line)
    by_name = {r.name: r for r in reports}
    in_flight, finished, pairs = 0, 0, 0
    progress.update(0, 0, force=True)
    try:
        while (queue or in_flight) and not (stop.requested and not in_flight):
            while queue and executor.slots > 0 and not stop.requested:
                executor.submit(queue.pop(0))
                in_flight += 1
            for result in executor.wait(0.2):
                in_flight -= 1
                report = by_name[result.task.name]
                report.results.append(result)
                pairs += result.pairs
                name = printable(report.name)
                for line in result.warnings:   # text from the bag: escaped (process.py did; again is safe)
                    line = printable(line, _LINE_LIMIT)
                    say(f"{line.split(':', 1)[0]}: {name}: {line.split(':', 1)[-1].strip()}"
                        if line.startswith(("warning:", "error:")) else f"{name}: {line}")
                if len(report.results) == report.tasks:
                    _finalise(report, request, manifest, identities[report.path], weights)
                    finished += 1
            if stop.requested and in_flight:
                executor.stop()
                deadline = time.monotonic() + _STOP_WAIT_S
                while in_flight and time.monotonic() < deadline:
                    for result in executor.wait(0.2):
                        in_flight -= 1
                        by_name[result.task.name].results.append(result)
                break
            progress.update(finished, pairs)
    finally:
        executor.close()
        progress.update(finished, pairs, force=True)
        progress.finish()
    for report in reports:
        if report.status == "pending":
            if report.results and len(report.results) == report.tasks:
                _finalise(report, request, manifest, identities[report.path], weights)
            else:
                report.status = "interrupted" if stop.requested else "failed"
                with contextlib.suppress(CCNeXtError, OSError):
                    _remove(_root(request, report.output), _partial(report.output), _ranges(report.output))
    return FleetOutcome(reports, interrupted=stop.requested)


def _manifest_notes(problems: list[str], ignored: int) -> list[str]:
    """warning: lines for the manifest lines ignored, the first few one by one."""
    lines = [f"warning: {printable(p, _LINE_LIMIT)}" for p in problems[:_PROBLEMS_SHOWN]]
    if ignored > len(lines):
        lines.append(f"warning: {ignored - len(lines)} more manifest lines ignored")
    return lines


def thread_plan(jobs: int, threads: int | None, cores: int) -> tuple[int, int, str | None]:
    """(jobs, threads per job, warning or None): jobs 0 = one per core; threads default so that
    jobs x threads <= cores; a warning when the user asks for more threads than cores."""
    jobs = cores if jobs == 0 else jobs
    if threads is None or threads == 0:
        threads = max(1, cores // jobs)
    warning = None
    if jobs * threads > cores:
        warning = (f"{jobs} jobs x {threads} threads = {jobs * threads} threads on {cores} cores: "
                   "oversubscribed, expect it slower than with fewer")
    return jobs, threads, warning


def cpu_count() -> int:
    """Cores this process may run on (the affinity mask, which containers and taskset narrow)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def process_many(args: Any, values: dict[str, Any], topics: StereoTopics | None,
                 outputs: tuple[str, ...], ray_executor: Callable[..., Any] | None = None,
                 rigs: Any = None, rig_values: dict[str, dict[str, Any]] | None = None) -> int:
    """`ccnext-bag process` with several inputs or with --jobs / --ray / --split-seconds (and --rigs:
    `rigs`, `rig_values` as process_bag takes them).

    One bag input (a bag path, not a folder of bags or a glob) is written to ``-o`` itself, as
    without these options, and has no manifest; otherwise each input goes to ``OUT_DIR/<name>/``
    with ``OUT_DIR/manifest.jsonl``. Prints warnings and the progress line on stderr, the table on
    stdout, one ``error:`` line per failed input on stderr; returns 0 when every input succeeded,
    1 otherwise (main turns a stop into 128 + signal). Raises FleetError for a user mistake.
    """
    if args.split_seconds is not None:
        try:
            check_split_seconds(args.split_seconds)
        except SplitError as err:
            raise FleetError(str(err)) from err
        refusal = split_refusal(values, "points" in outputs)
        if refusal:
            raise FleetError(refusal)
        for rig, own in (rig_values or {}).items():   # a rig's own temporal filter or cloud period
            refusal = split_refusal({**values, **own}, "points" in outputs) if own else None
            if refusal:
                raise FleetError(f"rig {rig}: {refusal}")
    if args.jobs < 0:
        raise FleetError(f"--jobs must be >= 0 (0: one per core), got {args.jobs}")
    from ccnext_ros.params import SPECS

    most = SPECS["num_threads"].max   # each worker's num_threads: refused here, not once per input
    if args.threads_per_job is not None and not 0 <= args.threads_per_job <= most:
        raise FleetError(f"--threads-per-job must be 0 to {most}, got {args.threads_per_job}")
    out = Path(args.out)
    single = len(args.bags) == 1 and Path(args.bags[0]).exists() and is_bag(Path(args.bags[0]))
    if single:
        if os.path.lexists(out):
            raise FleetError(f"{out}: output exists already, not overwriting")
        inputs = [Path(args.bags[0])]
        final = {inputs[0]: out}
        root = out.parent
    else:
        check_not_symlink(out, "output folder", OutputPathError)
        if out.exists() and not out.is_dir():
            raise FleetError(f"{out}: not a folder (with several inputs -o names the output folder)")
        inputs = expand_inputs(args.bags, exclude=out)
        if not inputs:
            raise FleetError("no bag among the inputs")
        final = {path: out / name for path, name in output_names(inputs).items()}
        root = out
        check_owned(root, out / MANIFEST_NAME, "manifest")
    check_outside_inputs(out, inputs)
    for output in final.values():   # nothing of the run may go through a symbolic link
        for path, what in owned_paths(output):
            check_owned(root, path, what)
    cores = cpu_count()
    # Without ranges each input is one task: no more jobs than inputs (each worker imports the
    # pipeline, ~100 MB or more); with ranges the pool starts workers only as tasks come.
    asked = cores if args.jobs == 0 else args.jobs
    few = len(inputs) if args.split_seconds is None else asked
    if args.ray is None and asked > few:
        print(f"note: --jobs {args.jobs}: {few} input{'s' * (few != 1)}, so {few} worker "
              f"process{'es' * (few != 1)}", file=sys.stderr)
    # Ray: a local instance of --jobs CPUs (default: every core), one task per --threads-per-job CPUs;
    # without ranges no more CPUs than the inputs' tasks take (ray starts a worker per CPU).
    ray_cpus = (args.jobs if args.jobs > 1 else cores) if args.ray is not None else 0
    if args.ray == "local" and args.split_seconds is None:
        ray_cpus = min(ray_cpus, len(inputs) * max(args.threads_per_job or 1, 1))
    jobs, threads, warning = thread_plan(ray_cpus or min(asked, few), args.threads_per_job, cores)
    pool_warns = args.ray is None and jobs > 1 and args.split_seconds is not None   # once ranges are known
    if warning and args.ray in (None, "local") and not pool_warns:   # a remote cluster's CPUs are not ours
        print(f"warning: {warning}", file=sys.stderr)
    settings = FleetSettings(values=values, topics=None if topics is None else (
        topics.left_image, topics.right_image, topics.left_info, topics.right_info), outputs=outputs,
        include_input=args.include_input, output_ns=args.output_ns, strict=args.strict,
        threads=threads if (jobs > 1 or args.ray is not None or args.threads_per_job) else 0,
        rigs=rigs, rig_values=rig_values)
    # what this run creates itself (and so may remove again when no input gave a pair)
    created = [] if os.path.lexists(out) else [out]
    if not os.path.lexists(root / PARTIAL_DIR):
        created.insert(0, root / PARTIAL_DIR)
    (out.parent if single else out).mkdir(parents=True, exist_ok=True)
    with output_lock(None if single else out):
        request = FleetRequest(tuple(inputs), final, settings, None if single else out / MANIFEST_NAME,
                               split_seconds=args.split_seconds or 0.0, verify=args.verify,
                               progress=not args.quiet, progress_interval_s=args.progress_interval, root=root)
        stop: StopRequest = args.stop
        if args.ray is not None:
            if ray_executor is None:
                raise FleetError("--ray needs a Ray executor (ccnext-bag passes ray_runner.RayExecutor)")
            address = None if args.ray == "local" else args.ray
            executor: Any = ray_executor(address, settings, num_cpus=ray_cpus, threads=threads)
        elif jobs > 1:
            executor = ProcessPool(jobs, settings, cores if pool_warns else None)
        else:
            executor = InlineExecutor(settings, stop)
        outcome = run_fleet(request, executor, stop)
        nothing = not outcome.interrupted and all(r.status == "failed" for r in outcome.reports)
        removed = nothing and _remove_created(root, created, out)
        for line in summary_table(outcome.reports):
            print(line)
        for report in outcome.failed:
            if report.error:
                print(f"error: {printable(report.name)}: {printable(report.error, _LINE_LIMIT)}",
                      file=sys.stderr)
        if removed and not single:
            print(f"nothing was written: {out} removed")
        elif not single:
            print(f"manifest: {request.manifest}")
        return 1 if outcome.failed and not outcome.interrupted else 0


def _remove_created(root: Path, created: Sequence[Path], out: Path) -> bool:
    """After a run in which every input failed: remove the folders it created (``created``: its
    ``.partial`` folder, OUT_DIR when it did not exist before), each only when empty (``rmdir``: a
    folder holding anything, or a symbolic link put in its place, is left as it is); True when
    ``out`` is gone, so that the same command with the fix starts afresh."""
    for path in created:
        with contextlib.suppress(CCNeXtError, OSError):   # rmdir of a symbolic link fails (ENOTDIR)
            if path != out:
                check_owned(root, path)
            os.rmdir(path)
    return out in created and not os.path.lexists(out)


__all__ = ["MANIFEST_MAX_BYTES", "MANIFEST_MAX_DEPTH", "MANIFEST_MAX_LINE", "OutputPathError", "check_owned",
           "check_outside_inputs",
           "json_depth", "output_files", "output_intact", "owned_paths", "parse_entry", "write_failure",
           "FleetError", "FleetOutcome", "FleetProgress", "FleetRequest", "FleetSettings", "FleetTask",
           "InlineExecutor", "InputIdentity", "Manifest", "ManifestEntry", "ProcessPool", "TaskResult",
           "cpu_count", "expand_inputs", "input_identity", "input_name", "output_lock", "output_complete",
           "output_names", "progress_line", "run_fleet", "run_task", "summary_table", "thread_plan",
           "weights_digest", "is_bag", "digest_files", "process_many"]
