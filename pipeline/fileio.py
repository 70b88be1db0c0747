"""File helpers every stage shares: atomic writes, validated JSON documents, SHA-256, UTC stamps.

Every JSON file Lumistage reads goes through ``load_json_object`` (and ``check_format`` for
versioned documents), so a missing, malformed or foreign file always gives one line
naming the file and the field.

Results that are whole or absent (docs/reliability.md): a writer holds ``output_lock`` on
its result, writes a new result folder beside the old one and swaps it in with
``replace_folder`` (or moves a set of files in, main file last, with ``commit_files``), and
tidies what killed writers left (``recover_folder``, ``clean_stale_temps``: temporary files
and folders carry their writer's pid). ``write_error`` turns an ``OSError`` into one line
naming the file and saying what to do.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator
from numbers import Integral, Real
from pathlib import Path
from typing import Any

from pipeline.errors import FileFormatError, LumistageError

try:
    import fcntl
except ImportError:  # not POSIX: output locks fall back to the recorded pid and start time
    fcntl = None  # type: ignore[assignment]


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def utc_now() -> str:
    t = time.time()
    return time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(t)) + f".{int(t % 1 * 1000):03d}Z"


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write to a temporary file in the same folder, fsync, then rename over ``path``.

    A crash leaves either the old file or the new one, never half of one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    # the writer's pid ends the name, so that a later writer can remove it once this one is gone
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=temp_suffix(), dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes 0600; sessions and models are shared files
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        if exc.filename in (None, tmp):  # a failed write or fsync names no file: name the one meant
            exc.filename, exc.filename2 = str(path), None
        raise
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | Path, doc: Any) -> None:
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def load_json_object(path: str | Path, missing: str | None = None) -> dict[str, Any]:
    """A JSON object from ``path``; ``missing`` replaces the message for a file that is not there."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise LumistageError(missing or f"{path}: file not found") from None
    except json.JSONDecodeError as exc:
        raise FileFormatError(path, f"line {exc.lineno} column {exc.colno}", exc.msg) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise LumistageError(f"{path}: cannot read: {exc}") from None
    if not isinstance(doc, dict):
        raise FileFormatError(path, "", "must be a JSON object")
    return doc


def check_format(doc: dict[str, Any], path: str | Path, fmt: str, max_version: int) -> int:
    """Check ``format`` is ``fmt`` and ``version`` is 1..``max_version``; returns the version."""
    if doc.get("format") != fmt:
        raise FileFormatError(path, "format", f"must be {fmt!r}, got {doc.get('format')!r}")
    version = doc.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or not 1 <= version <= max_version:
        raise FileFormatError(path, "version",
                              f"{version!r} is not supported (this build reads 1..{max_version})")
    return version


def read_json(path: str | Path, fmt: str, max_version: int, missing: str | None = None
              ) -> dict[str, Any]:
    """A JSON document whose ``format`` is ``fmt`` and ``version`` <= ``max_version``."""
    doc = load_json_object(path, missing)
    check_format(doc, path, fmt, max_version)
    return doc


def field(doc: dict[str, Any], path: str | Path, name: str, kind: type | tuple[type, ...]) -> Any:
    """``doc[a][b]`` for ``name = "a.b"``, type-checked; errors name the file and field."""
    cur: Any = doc
    for part in name.split("."):
        if not isinstance(cur, dict) or part not in cur:
            raise FileFormatError(path, name, "is missing")
        cur = cur[part]
    if (isinstance(cur, bool) and kind is not bool) or not isinstance(cur, kind):
        want = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise FileFormatError(path, name, f"must be {want}, got {type(cur).__name__}")
    return cur


# ---- errors of writes ----------------------------------------------------------------------------

DISK_FULL = (errno.ENOSPC, errno.EDQUOT)  # no space left, or the user's quota used up
_NO_ACCESS = (errno.EACCES, errno.EPERM, errno.EROFS)
_IN_THE_WAY = (errno.EEXIST, errno.ENOTDIR, errno.EISDIR, errno.ENOTEMPTY)


class WriteError(LumistageError):
    """A file could not be written: the message names it, says why and what to do."""

    def __init__(self, message: str, path: Path, code: int | None) -> None:
        super().__init__(message)
        self.path = path
        self.errno = code


def write_error(path: str | Path, exc: OSError, then: str = "then run the command again") -> WriteError:
    """One line for an ``OSError`` met while writing ``path``."""
    code = exc.errno
    why = exc.strerror or str(exc)
    if code in DISK_FULL:
        why, advice = "the disk is full", "free space on that disk or write somewhere else"
    elif code in _NO_ACCESS:
        advice = "check the folder's permissions or write somewhere else"
    elif code in _IN_THE_WAY:
        advice = "a file or folder is in the way: move it or choose another path"
    else:
        advice = "check the disk and the path"
    return WriteError(f"{path}: cannot write ({why}); {advice}, {then}", Path(path), code)


@contextlib.contextmanager
def write_errors_named(default: str | Path, moves: dict[Path, Path] | None = None,
                       then: str = "then run the command again") -> Iterator[None]:
    """Turn an ``OSError`` of the block into a ``WriteError`` naming the file it names, else
    ``default``; a file under a key of ``moves`` (a staging folder) is named where it was going."""
    try:
        yield
    except WriteError:
        raise
    except OSError as exc:
        shown = Path(exc.filename) if isinstance(exc.filename, str | os.PathLike) else Path(default)
        for src, dst in (moves or {}).items():
            with contextlib.suppress(ValueError):
                shown = dst / shown.relative_to(src)
                break
        raise write_error(shown, exc, then) from None


# ---- checks of parsed JSON documents ------------------------------------------------------

def non_finite_field(doc: Any, where: str = "") -> str | None:
    """The field path (``a.b[2]``) of a NaN or infinite number in a parsed JSON document, or
    None. Python's json reads ``NaN`` and ``Infinity`` without complaint."""
    try:
        json.dumps(doc, allow_nan=False)  # the quick check (C speed); the walk below names the field
        return None
    except (ValueError, TypeError):  # NaN or Infinity, or a value json cannot write (numpy): walk
        pass
    stack = [(where, doc)]
    while stack:  # iterative: a deeply nested file must not overflow the call stack
        path, value = stack.pop()
        if isinstance(value, Real) and not isinstance(value, Integral) and not math.isfinite(value):
            return path or "(document)"
        if isinstance(value, dict):
            stack.extend((f"{path}.{k}".lstrip("."), v) for k, v in reversed(value.items()))
        elif isinstance(value, list | tuple):
            stack.extend((f"{path}[{i}]", v) for i, v in reversed(list(enumerate(value))))
    return None


def short_repr(value: Any) -> str:
    """``repr`` cut to one short line for an error message: a damaged file may hold a huge
    number or list."""
    try:
        text = repr(value)
    except ValueError:  # an integer beyond Python's digit limit for str()
        return "a huge integer"
    return text if len(text) <= 40 else text[:37] + "..."



# ---- writers: their processes, their temporary files ---------------------------------------------

def temp_suffix() -> str:
    """Temporary files end in ``.PID.tmp``: the writer that left one can be told gone."""
    return f".{os.getpid()}.tmp"


def _proc_stat(pid: int) -> list[str] | None:
    """The fields of /proc/PID/stat after the command name (field 3 on), None without /proc."""
    try:  # the name, in parentheses, may itself hold spaces and parentheses
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None


def process_start_time(pid: int) -> str | None:
    """When process ``pid`` started (clock ticks after boot, /proc/PID/stat field 22), where known."""
    stat = _proc_stat(pid)
    return stat[19] if stat and len(stat) > 19 else None


def process_alive(pid: int, started: str | None = None) -> bool:
    """Whether ``pid`` runs (not a zombie) and, when ``started`` is given and known, is the
    process that started then (not a later one that was given the same pid)."""
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, OverflowError, ValueError):
        return False
    except PermissionError:  # another user's process
        pass
    stat = _proc_stat(pid)
    if stat is not None and stat[0] in ("Z", "X"):
        return False
    now = process_start_time(pid)
    return started is None or now is None or now == started


def _writer_gone(pid: int) -> bool:
    """A temporary of ``pid`` is stale: its writer is gone, or is this process, which under the
    lock of the folder it is writing has nothing in flight there."""
    return pid == os.getpid() or not process_alive(pid)


_TEMP_FILE = re.compile(r"^\..+\.(\d+)\.tmp(?:\.npz)?$")  # .NAME[.RANDOM].PID.tmp[.npz]
_STAGED = re.compile(r"^\.(?P<name>.+)\.(?P<kind>new|old)-(?P<pid>\d+)$")  # .NAME.new-PID, .NAME.old-PID


def clean_stale_temps(folder: str | Path, prefix: str = "") -> list[Path]:
    """Remove the temporary files of gone writers in ``folder`` (only names starting ``.PREFIX``);
    call it holding the folder's lock. Returns what was removed."""
    removed = []
    try:
        entries = list(os.scandir(folder))
    except OSError:  # no such folder yet
        return removed
    for entry in entries:
        m = _TEMP_FILE.match(entry.name)
        if (m and entry.name.startswith(f".{prefix}") and entry.is_file(follow_symlinks=False)
                and _writer_gone(int(m.group(1)))):
            with contextlib.suppress(FileNotFoundError):
                os.unlink(entry.path)
            removed.append(Path(entry.path))
    return removed


# ---- one writer per result ------------------------------------------------------------------------

class OutputLockedError(LumistageError):
    """Another process is writing the same result."""


def lock_path(target: str | Path) -> Path:
    """The lock of a result: ``.NAME.lock`` beside it, so that it outlives swapping the result."""
    target = Path(target)
    return target.parent / f".{target.name}.lock"


def _lock_holder(fd: int) -> tuple[int, str | None]:
    """(pid, start time) recorded in a lock file; (0, None) when unreadable."""
    try:
        os.lseek(fd, 0, os.SEEK_SET)
        doc = json.loads(os.read(fd, 4096).decode("utf-8") or "{}")
        return int(doc.get("pid", 0)), (None if doc.get("start_time") is None else str(doc["start_time"]))
    except (OSError, ValueError, TypeError, AttributeError):
        return 0, None


def _try_flock(fd: int) -> bool:
    """Take the kernel's exclusive lock (released when the holder dies); True without fcntl."""
    if fcntl is None:
        return True
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _still_at(fd: int, path: Path) -> bool:
    """Whether ``fd`` is still the file at ``path`` (a releasing holder unlinks it)."""
    try:
        st, own = os.stat(path), os.fstat(fd)
    except OSError:
        return False
    return (st.st_dev, st.st_ino) == (own.st_dev, own.st_ino)


def _acquire_lock(path: Path, target: Path, what: str) -> int:
    for _ in range(16):  # a holder releasing as we open: open the new file again
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        pid, started = _lock_holder(fd)
        # without flock the record decides: a live holder (same pid and start time) keeps it
        live_record = fcntl is None and bool(pid) and pid != os.getpid() and process_alive(pid, started)
        if not _try_flock(fd) or live_record:
            os.close(fd)
            raise OutputLockedError(f"another {what} is writing {target} (pid {pid or 'unknown'}); "
                                    "wait for it to finish or stop it")
        if _still_at(fd, path):
            # a dead holder's record is taken over: the kernel dropped its lock when it died
            doc = {"pid": os.getpid(), "start_time": process_start_time(os.getpid()), "writing": what,
                   "since": utc_now()}
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, (json.dumps(doc) + "\n").encode("utf-8"))
            return fd
        os.close(fd)
    raise OutputLockedError(f"{target}: could not take the lock {path}; another process keeps replacing it")


@contextlib.contextmanager
def output_lock(target: str | Path, what: str) -> Iterator[Path]:
    """Hold the exclusive lock of result ``target`` for the block: a second writer gets
    "another WHAT is writing TARGET (pid N)". The lock file records the holder's pid and start
    time; a dead holder's lock is taken over."""
    target = Path(target)
    path = lock_path(target)
    with write_errors_named(path):
        path.parent.mkdir(parents=True, exist_ok=True)
        fd = _acquire_lock(path, target, what)
    try:
        yield path
    finally:
        if _still_at(fd, path):
            with contextlib.suppress(OSError):
                path.unlink()  # while still holding it: whoever opened it retries on the new file
        os.close(fd)


# ---- results swapped in whole ---------------------------------------------------------------------

def staging_path(target: str | Path, kind: str = "new") -> Path:
    """``.NAME.new-PID`` (the result being written) or ``.NAME.old-PID`` (the one it replaces)."""
    target = Path(target)
    return target.parent / f".{target.name}.{kind}-{os.getpid()}"


def fresh_staging(target: str | Path) -> Path:
    """An empty staging folder for a new ``target`` beside it."""
    staged = staging_path(target)
    if staged.exists():
        shutil.rmtree(staged)
    staged.mkdir(parents=True)
    return staged


def fsync_folder(folder: str | Path) -> None:
    """Make renames in ``folder`` durable (where the system allows fsync of a folder)."""
    with contextlib.suppress(OSError, AttributeError):
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _finish_replaced(old: Path, target: Path, keep: Callable[[str], bool]) -> None:
    """Move what ``keep`` says is not part of the result (a user's notes) from the replaced
    folder into the new one, then delete the replaced folder."""
    with contextlib.suppress(OSError):
        for entry in os.scandir(old):
            if keep(entry.name) and not (target / entry.name).exists():
                os.rename(entry.path, target / entry.name)
    shutil.rmtree(old, ignore_errors=True)


def replace_folder(staged: Path, target: Path, keep: Callable[[str], bool] = lambda name: False) -> None:
    """Put the complete folder ``staged`` in the place of ``target`` by two renames: until then a
    reader sees the old folder whole, between them none (visibly absent), then the new one."""
    old = staging_path(target, "old")
    if old.exists():
        shutil.rmtree(old)
    had_old = target.exists()
    if had_old:
        os.rename(target, old)
    try:
        os.rename(staged, target)
    except BaseException:
        if had_old:
            os.rename(old, target)
        raise
    fsync_folder(target.parent)
    if had_old:
        _finish_replaced(old, target, keep)


def recover_folder(target: str | Path, keep: Callable[[str], bool] = lambda name: False) -> None:
    """Tidy what interrupted writers of ``target`` left beside it (call it holding the lock): a
    replaced folder whose replacement never arrived goes back in place; the rest is removed."""
    target = Path(target)
    try:
        entries = list(os.scandir(target.parent))
    except OSError:
        return
    for entry in sorted(entries, key=lambda e: e.name):
        m = _STAGED.match(entry.name)
        if not m or m["name"] != target.name or not _writer_gone(int(m["pid"])):
            continue
        path = Path(entry.path)
        if m["kind"] == "old" and not target.exists():
            os.rename(path, target)
        elif m["kind"] == "old":
            _finish_replaced(path, target, keep)
        else:
            shutil.rmtree(path, ignore_errors=True)


def commit_files(staged: Path, folder: Path, main: str, obsolete: Iterable[str] = ()) -> None:
    """Move the files written into ``staged`` into ``folder``, ``main`` last. The old ``main``
    is removed first, so a reader finds the old set, no main file (visibly incomplete), or the
    new set; ``obsolete`` names old side files the new set does not have."""
    (folder / main).unlink(missing_ok=True)
    fsync_folder(folder)
    for entry in sorted(os.scandir(staged), key=lambda e: e.name):
        if entry.name != main:
            os.replace(entry.path, folder / entry.name)
    for name in obsolete:
        (folder / name).unlink(missing_ok=True)
    os.replace(staged / main, folder / main)
    fsync_folder(folder)
    shutil.rmtree(staged, ignore_errors=True)
