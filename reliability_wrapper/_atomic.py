"""Write a file atomically, with the permissions any other file written there would get.

The bytes go to a temporary file in the target directory, are flushed to disk and
moved over the target, so a reader sees the old file or the new one, never a part.
The temporary file is opened with mode ``0o666`` and the process umask (and any
default ACL of the directory) applies, as for ``open(path, "w")``; overwriting an
existing file keeps that file's mode. A writer killed mid-write (``SIGKILL``, power
cut) cannot remove its temporary file, so every write first removes the stale
temporary files of earlier writes of the same target: those of a process of this host
that no longer runs, and any older than :data:`STALE_AFTER_S`.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import socket
import stat
import time
from pathlib import Path

#: A temporary file older than this (seconds) is stale whoever wrote it: a save takes far less.
STALE_AFTER_S = 3600.0


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9-]", "-", socket.gethostname())[:64] or "host"


def _temp_pattern(name: str) -> re.Pattern[str]:
    # ours: .<name>.<host>.<pid>.<16 hex>.tmp; older releases: tempfile.mkstemp's .<name>.<8 chars>.tmp
    return re.compile(rf"^\.{re.escape(name)}\.(?:(?P<host>[A-Za-z0-9-]+)\.(?P<pid>\d+)\.[0-9a-f]{{16}}|[a-z0-9_]{{8}})\.tmp$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """Remove temporary files that earlier, interrupted writes of ``path`` left behind.

    :param path: the target file.
    :return: the files removed.
    """
    pattern, host, now, removed = _temp_pattern(path.name), _host(), time.time(), []
    try:
        entries = list(os.scandir(path.parent))
    except OSError:
        return removed
    for entry in entries:
        m = pattern.match(entry.name)
        if m is None or not entry.is_file(follow_symlinks=False):
            continue
        try:
            old = now - entry.stat(follow_symlinks=False).st_mtime > STALE_AFTER_S
        except OSError:
            continue
        dead = m["pid"] is not None and m["host"] == host and int(m["pid"]) != os.getpid() and not _alive(int(m["pid"]))
        if old or dead:
            with contextlib.suppress(OSError):
                os.unlink(entry.path)
                removed.append(Path(entry.path))
    return removed


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (see the module docstring).

    A symbolic link is followed, as ``open(path, "w")`` would: the file it points to is
    replaced and the link stays.

    :param path: the target file; its directory must exist.
    :param data: the new contents.
    :raises OSError: if the directory is not writable, or ``path`` is a directory (the old file stays whole).
    """
    if os.path.islink(path):
        path = Path(os.path.realpath(path))
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a directory; give the path of a file to write")
    remove_stale_temporaries(path)
    try:
        old_mode: int | None = stat.S_IMODE(os.stat(path).st_mode)
    except OSError:
        old_mode = None
    tmp = path.with_name(f".{path.name}.{_host()}.{os.getpid()}.{secrets.token_hex(8)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            if old_mode is not None:
                os.chmod(tmp, old_mode)
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    with contextlib.suppress(OSError):  # make the rename itself durable where the OS allows it
        dir_fd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dir_fd)
        finally:
            os.close(dir_fd)
