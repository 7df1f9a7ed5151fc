"""What a killed run leaves, and who may remove it (:mod:`cdsm_casadi.core.debris`).

The owners are real processes: a dead one is a subprocess that has exited (its PID and start time
read while it ran), a live one a subprocess that sleeps, a reused PID the live one's with another
start time. The callers: atomic writes (``core._io``) and the compile cache (``core._build``)
remove their own kind of temporary file, left by a dead owner, and nothing else.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import casadi as ca
import pytest

from cdsm_casadi.core import _build
from cdsm_casadi.core._io import atomic_write_text
from cdsm_casadi.core.debris import (OTHER_HOST_AGE, TAG_PATTERN, owner_alive, owner_tag, parse_tag, process_start,
                                     remove_stale, remove_stale_once)

pytestmark = pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="start times need /proc (Linux)")


@pytest.fixture(scope="module")
def owners():
    """(dead tag, live tag, reused tag, host): owner tags of an exited process, a running one and
    the running one's PID with another start time."""
    host = owner_tag().split("-")[0]
    p = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(1)"])
    dead = f"{host}-{p.pid}-{process_start(p.pid)}-1"
    p.wait()
    live = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(300)"])
    start = process_start(live.pid)
    yield dead, f"{host}-{live.pid}-{start}-1", f"{host}-{live.pid}-{start + 1}-1", host
    live.kill()
    live.wait()


def test_tags_and_owners(owners):
    dead, live, reused, host = owners
    me = owner_tag()
    assert re.fullmatch(TAG_PATTERN, me) and parse_tag(me)[1:3] == (os.getpid(), process_start(os.getpid()))
    assert parse_tag(me)[3] == threading.get_ident()
    seen = []
    t = threading.Thread(target=lambda: seen.append(owner_tag()))
    t.start()
    t.join()
    assert seen[0] != me and seen[0].rsplit("-", 1)[0] == me.rsplit("-", 1)[0]     # same process, another thread
    assert owner_alive(me) and owner_alive(seen[0])         # the thread has ended: its process has not
    assert owner_alive(live) and not owner_alive(dead) and not owner_alive(reused)
    assert owner_alive("otherhost-1-1-1")                   # cannot be asked: alive
    assert not owner_alive("not a tag") and parse_tag("a-1-2") is None
    assert process_start(os.getpid()) > 0 and process_start(int(dead.split("-")[1])) is None


def test_remove_stale_removes_only_its_pattern_and_dead_owners(owners, tmp_path):
    dead, live, reused, host = owners
    mine = owner_tag()
    pat = rf"\.out\.staging-(?P<tag>{TAG_PATTERN})"
    gone = [f".out.staging-{dead}", f".out.staging-{reused}", ".out.staging-otherhost-5-5-5"]
    keep = [f".out.staging-{live}", f".out.staging-{mine}", ".out.staging-otherhost-6-6-6",
            f".out.staging-{dead}.x", f"x.out.staging-{dead}", f".out2.staging-{dead}", ".out.staging-nohost"]
    for n in gone + keep:
        (tmp_path / n).mkdir()
        (tmp_path / n / "f").write_text("data")
    (tmp_path / f".out.staging-{dead}" / "sub").mkdir()      # a tree: removed whole
    link_target = tmp_path / "precious"
    link_target.mkdir()
    (link_target / "f").write_text("keep")
    os.symlink(link_target, tmp_path / f".out.staging-{dead}" / "link")    # never followed
    old = time.time() - OTHER_HOST_AGE - 60
    os.utime(tmp_path / ".out.staging-otherhost-5-5-5", (old, old))
    removed = remove_stale(tmp_path, pat)
    assert sorted(p.name for p in removed) == sorted(gone)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep + ["precious"])
    assert (link_target / "f").read_text() == "keep"
    assert remove_stale(tmp_path / "missing", pat) == []
    with pytest.raises(ValueError, match="no group named 'tag'"):
        remove_stale(tmp_path, r"\.out\.staging-.*")
    # once per process and folder: a second sweep does not look again
    (tmp_path / f".out.staging-{dead}").mkdir()
    assert [p.name for p in remove_stale_once(tmp_path, pat)] == [f".out.staging-{dead}"]
    (tmp_path / f".out.staging-{dead}").mkdir()
    assert remove_stale_once(tmp_path, pat) == [] and (tmp_path / f".out.staging-{dead}").exists()


def test_atomic_write_removes_its_dead_temp_files(owners, tmp_path):
    """`kill -9` between create and rename leaves ``.NAME.<tag>.<random>.tmp``: the next write of
    NAME removes it when its owner is gone; a live writer's, another file's, and look-alikes stay."""
    dead, live, reused, host = owners
    target = tmp_path / "curve.json"
    gone = [f".curve.json.{dead}.0123abcd.tmp", f".curve.json.{reused}.0123abcd.tmp"]
    keep = [f".curve.json.{live}.0123abcd.tmp", f".curve.json.{owner_tag()}.0123abcd.tmp",
            f".other.json.{dead}.0123abcd.tmp", f".curve.json.{dead}.0123abcdx.tmp", "notes.tmp"]
    for n in gone + keep:
        (tmp_path / n).write_text("half")
    atomic_write_text(target, "{}")
    assert target.read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(keep + ["curve.json"])


def test_compile_cache_removes_dead_temp_libraries(owners, tmp_path, monkeypatch):
    """compile_cached's temporary library ``.NAME_KEY.so.<tag>.tmp``, left by a dead build, is gone
    after the next process's first use of the cache; a live build's stays; the build works."""
    dead, live, reused, host = owners
    monkeypatch.setenv("CDSM_CACHE_DIR", str(tmp_path))
    gone = [f".f_{'a' * 20}.so.{dead}.tmp"]
    keep = [f".f_{'b' * 20}.so.{live}.tmp", f"f_{'c' * 20}.so", f".f_{'d' * 20}.so.{dead}.tmp.c"]
    for n in gone + keep:
        (tmp_path / n).write_text("x")
    x = ca.SX.sym("x")
    fns = _build.compile_cached([ca.Function("twice_debris", [x], [2 * x])], "debris_test")
    assert float(fns["twice_debris"](3.0)) == 6.0
    names = {p.name for p in tmp_path.iterdir()}
    assert not names & set(gone) and set(keep) <= names
    assert not [n for n in names if n.endswith(".tmp") and n not in keep]      # its own temp renamed away
