"""Temporary files and folders that say who made them, and the clean-up of those a dead run left.

A run killed part-way (``kill -9``, a power cut) cannot remove its staging folder or its
half-built library. Each such name carries its maker's :func:`owner_tag`::

    <host>-<pid>-<start>-<thread>      e.g.  buildbox-48211-1933004-140031186442048

``host``: the host name's letters and digits; ``pid``; ``start``: the process's start time
(``/proc/<pid>/stat`` field 22, clock ticks since boot; 0 where there is no ``/proc``);
``thread``: ``threading.get_ident()`` (several threads of one process stage side by side).

:func:`remove_stale` deletes the entries of one folder whose names match a caller's pattern
exactly (its own kind of debris, nothing else) and whose maker is gone:

* made on this host: the process ``pid`` no longer runs, is a zombie, or runs with another start
  time (the PID was reused). The current process's own entries are never removed (another of
  its threads may be using one);
* made on another host (a shared file system): no process there can be asked, so only when the
  entry is older than :data:`OTHER_HOST_AGE` (a day).

Layer 0 (foundation): the standard library only.
"""
from __future__ import annotations

import os
import re
import shutil
import socket
import threading
import time
import warnings
from pathlib import Path

from .messages import show

__all__ = ["OTHER_HOST_AGE", "TAG_PATTERN", "owner_tag", "parse_tag", "process_start", "owner_alive",
           "remove_stale", "remove_stale_once"]

#: seconds after which an entry made on another host counts as left behind
OTHER_HOST_AGE = 24 * 3600.0
#: a regular expression (no anchors, no groups) matching any :func:`owner_tag`
TAG_PATTERN = r"[A-Za-z0-9]+-[0-9]+-[0-9]+-[0-9]+"


def _host() -> str:
    h = re.sub(r"[^A-Za-z0-9]", "", socket.gethostname())[:40]
    return h or "host"


def process_start(pid: int) -> int | None:
    """The start time of process ``pid`` (clock ticks since boot, from ``/proc``); None when no such
    process runs (or it is a zombie: it has exited); 0 when it runs but the system has no
    ``/proc`` (the start time is unknown)."""
    try:
        with open(f"/proc/{int(pid)}/stat", "rb") as fh:
            stat = fh.read().decode("ascii", "replace")
    except OSError:     # no /proc, or the process is hidden from us (hidepid): ask the kernel
        stat = None
    if stat is not None:
        fields = stat[stat.rfind(")") + 2:].split()     # after "pid (comm) ": state, ppid, ...
        if not fields or fields[0] in ("Z", "X", "x"):
            return None
        return int(fields[19])                          # field 22 of the whole line
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return None
    except PermissionError:                             # runs, as another user
        pass
    return 0


_HOST = _host()
_PID = os.getpid()
_START = process_start(_PID) or 0
_LOCK = threading.Lock()
_SWEPT: set = set()


def _me() -> tuple[int, int]:
    """(pid, start) of the current process (after a fork: the child's own)."""
    global _PID, _START
    pid = os.getpid()
    if pid != _PID:
        _PID, _START = pid, process_start(pid) or 0
    return _PID, _START


def owner_tag() -> str:
    """``<host>-<pid>-<start>-<thread>`` of the calling thread (see the module docstring)."""
    pid, start = _me()
    return f"{_HOST}-{pid}-{start}-{threading.get_ident()}"


def parse_tag(tag: str) -> tuple[str, int, int, int] | None:
    """(host, pid, start, thread) of a tag, or None if it is not one."""
    m = re.fullmatch(r"([A-Za-z0-9]+)-([0-9]+)-([0-9]+)-([0-9]+)", tag)
    if m is None:
        return None
    return m.group(1), int(m.group(2)), int(m.group(3)), int(m.group(4))


def owner_alive(tag: str) -> bool:
    """Whether the maker of an entry with this tag may still be using it: True for the current
    process, for a process of this host with that PID and start time, and for any other host's
    (it cannot be asked); False for a tag that is not one."""
    parsed = parse_tag(tag)
    if parsed is None:
        return False
    host, pid, start, _ = parsed
    if host != _HOST:
        return True
    me, my_start = _me()
    if pid == me:
        return start == my_start
    now = process_start(pid)
    if now is None:
        return False
    return not (start and now and now != start)          # another start time: the PID was reused


def _remove(path: Path) -> bool:
    try:
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        else:
            path.unlink()
        return True
    except FileNotFoundError:        # another run cleaned it first
        return False
    except OSError as exc:           # a clean-up never fails the work that asked for it
        warnings.warn(f"could not remove {path}, left behind by a run that has ended: {exc}")
        return False


def remove_stale(folder, pattern: str | re.Pattern, *, now: float | None = None) -> list[Path]:
    """Delete the entries of ``folder`` whose whole name matches ``pattern`` (a regular expression
    with a group named ``tag`` holding an :func:`owner_tag`) and whose maker is gone (see the module
    docstring). Returns what was removed. A missing folder or an entry another run removes at the
    same time is no error; one that cannot be removed (permissions) gives a warning."""
    rx = re.compile(pattern) if isinstance(pattern, str) else pattern
    if "tag" not in rx.groupindex:
        raise ValueError(f"remove_stale: the pattern {show(rx.pattern)} has no group named 'tag'")
    folder = Path(folder)
    try:
        entries = list(os.scandir(folder))
    except (FileNotFoundError, NotADirectoryError):
        return []
    t = time.time() if now is None else now
    removed = []
    for e in entries:
        m = rx.fullmatch(e.name)
        if m is None:
            continue
        parsed = parse_tag(m.group("tag"))
        if parsed is None:
            continue
        if parsed[0] != _HOST:
            try:
                age = t - e.stat(follow_symlinks=False).st_mtime
            except FileNotFoundError:
                continue
            if age < OTHER_HOST_AGE:
                continue
        elif owner_alive(m.group("tag")):
            continue
        if _remove(Path(e.path)):
            removed.append(Path(e.path))
    return removed


def remove_stale_once(folder, pattern: str | re.Pattern) -> list[Path]:
    """:func:`remove_stale`, at most once per process for each folder and pattern (for caches that
    are used on every call). Thread-safe."""
    rx = re.compile(pattern) if isinstance(pattern, str) else pattern
    key = (os.path.abspath(folder), rx.pattern, _me()[0])
    with _LOCK:
        if key in _SWEPT:
            return []
        _SWEPT.add(key)
    return remove_stale(folder, rx)
