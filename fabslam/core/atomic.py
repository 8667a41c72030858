"""Atomic outputs: nothing half-written is ever left where a complete result is expected.

Files are written to a temporary sibling and renamed into place. Output folders are built
under a temporary sibling (`.NAME.partial-PID-XXXX`) and switched in when complete: where
Linux has `renameat2(RENAME_EXCHANGE)` the new and the old folder swap names in one atomic
step (there is never a moment with nothing at the path), elsewhere the old folder is moved
aside (`.NAME.old-PID`) and the new one moved in. Leftovers of a process that died
mid-write are cleaned (and logged) the next time the path is written or opened; an old
version moved aside by a process that died before the new one moved in is put back.

An output folder carries a marker file (`.fabslam-output`, naming its kind); a folder that
is neither empty nor a previous fabslam output of the same kind is never replaced unless the
caller says `force`. A path can be locked (`path_lock`) by one writer at a time.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import errno
import fcntl
import json
import logging
import os
import re
import secrets
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any

from fabslam.core.errors import OutputError

logger = logging.getLogger(__name__)

MARKER = ".fabslam-output"

# renameat2(2): AT_FDCWD makes both paths relative to the working directory.
_AT_FDCWD = -100
_RENAME_EXCHANGE = 2


def _load_renameat2():
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        fn = libc.renameat2
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    fn.restype = ctypes.c_int
    return fn


_renameat2 = _load_renameat2()


def _exchange(a: Path, b: Path) -> bool:
    """Swap the names of two existing paths in one atomic step.

    Returns:
        True when swapped; False when the OS or file system has no RENAME_EXCHANGE (the
        caller then falls back to two renames).

    Raises:
        OSError: the exchange was possible but failed (e.g. permissions).
    """
    if _renameat2 is None:
        return False
    if _renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(a))


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _fsync_dir(path: Path) -> None:
    """Make a rename in `path` durable (best effort: not every file system allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# Errors of writing (not of reading an input inside the `with` body): reported as the
# output's problem.
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM,
                 errno.EFBIG, errno.EISDIR, errno.ENOTDIR, errno.EEXIST}


def _cannot_write(path: Path, exc: OSError) -> OutputError:
    """The output error naming the final path (not a temporary name inside it)."""
    reason = exc.strerror or str(exc)
    hint = " (the disk is full)" if exc.errno == errno.ENOSPC else ""
    return OutputError(f"{path}: cannot write: {reason}{hint}")


@contextlib.contextmanager
def atomic_file(path: str | os.PathLike[str], mode: str = "w") -> Iterator[IO[Any]]:
    """Open a temporary sibling of `path` for writing; rename it onto `path` on success.

    Args:
        path: final file path.
        mode: "w" (text) or "wb" (binary).

    Yields:
        The open file object.

    Raises:
        OutputError: `path` is a folder, or cannot be written (read-only, disk full); the
            message names the path.
    """
    path = Path(path)
    check_output_file(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        raise _cannot_write(path, exc) from exc
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        # mkstemp creates 0600; give the file the permissions a plain open() would.
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise _cannot_write(path, exc) from exc
        raise


def check_output_file(path: str | os.PathLike[str]) -> None:
    """Refuse, before any work, an output file path that is a folder.

    Raises:
        OutputError: `path` is a folder.
    """
    if Path(path).is_dir():
        raise OutputError(f"{path}: is a folder; give a file name to write")


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write text to `path` atomically."""
    with atomic_file(path, "w") as fh:
        fh.write(text)


# ---------------------------------------------------------------------------------------------
# Output folders


def _pid_alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _leftovers(path: Path) -> tuple[list[tuple[Path, int | None]], list[tuple[Path, int | None]]]:
    """(partial folders, old versions) beside `path`, each with the pid that made it (None
    for names of fabslam versions that did not record it)."""
    partial = re.compile(rf"^\.{re.escape(path.name)}\.(?:partial-(\d+)-\w+|\w+\.partial)$")
    old = re.compile(rf"^\.{re.escape(path.name)}\.old-(\d+)$")
    partials: list[tuple[Path, int | None]] = []
    olds: list[tuple[Path, int | None]] = []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return [], []
    for e in entries:
        if m := partial.match(e.name):
            partials.append((Path(e.path), int(m.group(1)) if m.group(1) else None))
        elif m := old.match(e.name):
            olds.append((Path(e.path), int(m.group(1))))
    return partials, olds


def clean_leftovers(path: str | os.PathLike[str]) -> list[str]:
    """Recover or remove what writers of `path` that died mid-write left beside it.

    An old version moved aside (the two-rename fallback) by a process that died before the
    new version moved in is put back when nothing is at `path`; other leftovers of dead
    processes are removed. Leftovers of live processes are not touched.

    Returns:
        One line per action taken (also logged).
    """
    path = Path(path)
    partials, olds = _leftovers(path)
    done = []
    for p, pid in sorted(olds, key=lambda x: x[0].name):
        if pid is not None and _pid_alive(pid):
            continue
        if not os.path.lexists(path):
            try:
                os.rename(p, path)
            except OSError as exc:
                logger.warning("%s: could not restore the previous version %s (%s)", path,
                               p.name, exc)
                continue
            done.append(f"{path}: restored the previous version left at {p.name} by "
                        f"process {pid}, which stopped mid-write")
        else:
            shutil.rmtree(p, ignore_errors=True)
            done.append(f"{path}: removed {p.name}, an old version left by process {pid}")
    for p, pid in partials:
        if pid is not None and _pid_alive(pid):
            continue
        shutil.rmtree(p, ignore_errors=True)
        done.append(f"{path}: removed {p.name}, an unfinished write"
                    + (f" of process {pid}" if pid is not None else ""))
    for line in done:
        logger.warning("%s", line)
    return done


def output_kind(path: str | os.PathLike[str]) -> str | None:
    """The kind recorded in a fabslam output folder's marker, or None."""
    try:
        rec = json.loads((Path(path) / MARKER).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return rec.get("kind") if isinstance(rec, dict) else None


def check_output_dir(
    path: str | os.PathLike[str], kind: str, legacy: Sequence[str] = (), force: bool = False
) -> None:
    """Refuse to replace what fabslam did not write.

    Args:
        path: the output folder about to be (re)written.
        kind: what is written there ("map", "run", "export", ...).
        legacy: files that all together identify an output of this kind written before
            the marker existed (e.g. ("map.json",)).
        force: replace a non-empty folder or a file anyway.

    Raises:
        OutputError: `path` is a file, another kind of fabslam output, or a non-empty
            folder that is not a fabslam output of this kind (and not `force`).
    """
    path = Path(path)
    if not os.path.lexists(path) or force:
        return
    if not path.is_dir():
        raise OutputError(f"{path}: exists and is not a folder; fabslam writes the {kind} "
                          "folder only where nothing is or where it wrote one before (choose "
                          "another path, or --force to replace it)")
    found = output_kind(path)
    if found == kind:
        return
    if found is not None:
        raise OutputError(f"{path}: holds a fabslam {found} output, not a {kind} output; "
                          "choose another path (or --force to replace it)")
    try:
        empty = not any(path.iterdir())
    except OSError as exc:
        raise OutputError(f"{path}: cannot read the folder ({exc.strerror})") from exc
    if empty or (legacy and all((path / f).exists() for f in legacy)):
        return
    raise OutputError(f"{path}: folder exists, is not empty and is not a fabslam {kind} "
                      "output; fabslam never replaces files it did not write (choose another "
                      "path, or --force to replace it)")


@contextlib.contextmanager
def atomic_directory(
    path: str | os.PathLike[str], kind: str | None = None, legacy: Sequence[str] = (),
    force: bool = False,
) -> Iterator[Path]:
    """Build an output folder under a temporary sibling name, switch it in when done.

    If `path` already exists it is replaced only after the new folder is complete (in one
    atomic exchange where the OS has it); if the body raises, the temporary folder is
    removed and `path` is untouched.

    Args:
        path: the output folder.
        kind: what the folder is ("map", "run", ...): recorded in its marker file, and an
            existing folder at `path` must be empty or an output of the same kind
            (`check_output_dir`). None: no check, no marker (e.g. a folder inside an output).
        legacy: files identifying an output of this kind that predates markers.
        force: replace whatever is at `path`.

    Yields:
        The temporary folder to write into.

    Raises:
        OutputError: `path` holds something fabslam must not replace, or cannot be written.
    """
    path = Path(path)
    clean_leftovers(path)
    if kind is not None:
        check_output_dir(path, kind, legacy, force)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}-{secrets.token_hex(4)}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        os.mkdir(tmp, 0o777)
    except OSError as exc:
        raise _cannot_write(path, exc) from exc
    try:
        yield tmp
        if kind is not None:
            write_text_atomic(tmp / MARKER, json.dumps({"kind": kind}) + "\n")
        _switch_in(tmp, path)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(exc, OutputError) and isinstance(exc.__cause__, OSError):
            # A file inside the folder: name the output, not its temporary name.
            raise _cannot_write(path, exc.__cause__) from exc.__cause__
        if isinstance(exc, OSError) and exc.errno in _WRITE_ERRNOS:
            raise _cannot_write(path, exc) from exc
        raise


def _switch_in(tmp: Path, path: Path) -> None:
    """Put the complete folder `tmp` at `path`, then remove the version it replaced."""
    if os.path.lexists(path) and not path.is_dir():
        # A file (the caller forced it): rename() cannot put a folder over a file.
        os.unlink(path)
    if not os.path.lexists(path):
        os.rename(tmp, path)
    elif _exchange(tmp, path):
        # `tmp` now holds the previous version.
        shutil.rmtree(tmp, ignore_errors=True)
    else:
        old = path.with_name(f".{path.name}.old-{os.getpid()}")
        os.rename(path, old)
        os.rename(tmp, path)
        shutil.rmtree(old, ignore_errors=True)
    _fsync_dir(path.parent)


# ---------------------------------------------------------------------------------------------
# One writer per path


def lock_path(path: str | os.PathLike[str]) -> Path:
    """The lock file of `path`: a hidden sibling, so it survives `path`'s replacement."""
    path = Path(path)
    return path.with_name(f".{path.name}.lock")


@contextlib.contextmanager
def path_lock(
    path: str | os.PathLike[str], wait: bool = True, what: str = "path"
) -> Iterator[None]:
    """Hold the exclusive lock of `path` (one writer at a time, across processes).

    The lock is `flock` on the sibling file `lock_path(path)`, which is never removed
    (removing lock files races with the next locker); the kernel releases it when the
    holder exits, however it exits.

    Args:
        path: the path whose writers are serialised (e.g. a map folder).
        wait: wait for the holder (with a logged message) or fail at once.
        what: what `path` is, for messages.

    Raises:
        OutputError: the lock file cannot be created, or (not `wait`) another process
            holds the lock.
    """
    path = Path(path)
    lp = lock_path(path)
    try:
        lp.parent.mkdir(parents=True, exist_ok=True)
        fd = os.open(lp, os.O_RDWR | os.O_CREAT, 0o666)
    except OSError as exc:
        raise _cannot_write(lp, exc) from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode("ascii", "replace").strip() or "?"
            if not wait:
                raise OutputError(f"{path}: another fabslam process (pid {holder}) is writing "
                                  f"this {what}; try again later (without --no-wait to wait)"
                                  ) from None
            logger.warning("%s: waiting for another fabslam process (pid %s) writing this %s",
                           path, holder, what)
            fcntl.flock(fd, fcntl.LOCK_EX)
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield
    finally:
        os.close(fd)
