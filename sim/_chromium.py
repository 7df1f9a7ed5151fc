"""Headless Chromium screenshots of a local HTML file (the meshcat scene check).

The flags are the ones measured to render WebGL in software on a machine with no display and no
GPU (``../shared/NOTES.md``): SwiftShader through ``--enable-unsafe-swiftshader`` (not
``--use-gl=swiftshader``, which gives a blank page), a fresh profile directory per run, no network
services, and a virtual-time budget so that a page that keeps animating still gets its screenshot.
"""
from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

from cdsm_casadi.core.messages import show

#: executables tried in order when ``CDSM_CHROMIUM`` is not set
CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable", "chrome")

FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--hide-scrollbars",
    "--mute-audio",
)


class ChromiumNotFound(RuntimeError):
    """No Chromium executable: set ``CDSM_CHROMIUM`` or install Debian's ``chromium``."""


def find_chromium() -> str:
    """Path of the Chromium executable (``$CDSM_CHROMIUM`` first, then :data:`CANDIDATES`)."""
    env = os.environ.get("CDSM_CHROMIUM")
    if env:
        path = shutil.which(env)
        if path is None:
            raise ChromiumNotFound(f"CDSM_CHROMIUM={show(env)} is not an executable")
        return path
    for name in CANDIDATES:
        path = shutil.which(name)
        if path is not None:
            return path
    raise ChromiumNotFound(
        "no Chromium executable found (tried " + ", ".join(CANDIDATES) + " on PATH); install "
        "Debian's `chromium` (apt-get install chromium) or point CDSM_CHROMIUM at one")


def screenshot(html_path, png_path, *, size=(1280, 800), budget_ms=15000,
               at: float | str | None = None, timeout_s: float | None = None) -> Path:
    """Render ``html_path`` in headless Chromium and write a PNG screenshot to ``png_path``.

    size : (width, height) in pixels. budget_ms : virtual time the page gets before the shot
    (meshcat animations advance in virtual time, so a non-looping animation shorter than the
    budget is shown at its last frame; how far a shorter budget gets is not reproducible: page
    loading runs in real time). at : seconds into the animation, or ``"end"``, to hold it at
    (pages from ``cdsm_casadi.sim.viz`` read it from the URL fragment ``#t=...``); None lets it play.
    timeout_s : wall-clock limit for the screenshot to be written (default budget + 90 s).

    The call returns as soon as Chromium has reported the screenshot written and the file has
    that size; a browser that then does not exit within :data:`EXIT_GRACE_S` is stopped (see
    :func:`_wait_for_screenshot`). Raises :class:`ChromiumNotFound` if there is no Chromium,
    ``FileNotFoundError`` if the page does not exist, ``RuntimeError`` (with Chromium's stderr)
    if no screenshot was written.
    """
    html_path = Path(html_path).resolve()
    png_path = Path(png_path).resolve()
    if not html_path.is_file():
        raise FileNotFoundError(f"no such HTML file: {html_path}")
    w, h = (int(v) for v in size)
    if w <= 0 or h <= 0:
        raise ValueError(f"size must be positive, got {show(size)}")
    if budget_ms <= 0:
        raise ValueError(f"budget_ms must be positive, got {show(budget_ms)}")
    url = html_path.as_uri()
    if at is not None:
        if at != "end" and not (isinstance(at, (int, float)) and at >= 0):
            raise ValueError(f"at must be a time >= 0 or 'end', got {show(at)}")
        url += f"#t={at}"
    exe = find_chromium()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    if png_path.exists():
        png_path.unlink()
    timeout = float(timeout_s) if timeout_s is not None else budget_ms / 1000.0 + 90.0
    with tempfile.TemporaryDirectory(prefix="cdsm-chromium-") as tmp:
        profile = os.path.join(tmp, "profile")
        cmd = [exe, *FLAGS, f"--user-data-dir={profile}", f"--window-size={w},{h}",
               f"--virtual-time-budget={int(budget_ms)}", f"--screenshot={png_path}",
               url]
        log_path = os.path.join(tmp, "stderr.log")
        t0 = time.perf_counter()
        with open(log_path, "wb") as log:
            # own process group: Chromium forks zygote/renderer/GPU helpers; the whole group (and
            # only it) is killed when the call ends, so that no helper outlives it. stderr goes to
            # a file that is read while the browser runs (no pipe to fill, no reader thread).
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log,
                                    stdin=subprocess.DEVNULL, start_new_session=True)
            try:
                written, hung = _wait_for_screenshot(proc, log_path, png_path, timeout)
            finally:
                _kill_group(proc)
                proc.wait()
        elapsed = time.perf_counter() - t0
        err = _read_bytes(log_path)
    if written is None and not hung and proc.returncode == 0 and _nonempty(png_path):
        written = png_path.stat().st_size     # a build that exits without the "written" line
    if written is None:
        if hung:
            raise RuntimeError(f"chromium did not finish within {timeout:.0f} s rendering "
                               f"{html_path} and wrote no screenshot; stderr tail:\n{_tail(err)}")
        raise RuntimeError(f"chromium (exit code {proc.returncode}, {elapsed:.1f} s) wrote no "
                           f"screenshot of {html_path}; stderr tail:\n{_tail(err)}")
    return png_path


#: Chromium's own line once ``--screenshot`` has written its file (``N bytes written to file P``)
_WRITTEN = re.compile(rb"(\d+) bytes written to file (.+)")
#: after that line, how long the browser may take to exit by itself before its group is killed
EXIT_GRACE_S = 2.0
_POLL_S = 0.05


def _wait_for_screenshot(proc: subprocess.Popen, log_path: str, png_path: Path,
                         timeout: float) -> tuple[int | None, bool]:
    """Wait until Chromium reports the screenshot written (and the file holds that many bytes),
    it exits, or ``timeout`` seconds pass. Returns (bytes written or None, timed out).

    Headless Chromium sometimes hangs in its shutdown *after* writing the screenshot (seen in this
    project's full test suite: a 105 s stall on a page that renders in 8 s; reported upstream for
    new-headless builds since 121). The screenshot is done once Chromium has said so and the file
    has its size, so the browser is given :data:`EXIT_GRACE_S` to exit and then stopped, instead
    of waiting for an exit that may never come.
    """
    deadline = time.monotonic() + timeout
    done_at = None
    while True:
        code = proc.poll()
        n = _written_bytes(log_path, png_path)
        if n is not None and done_at is None:
            done_at = time.monotonic()
        if code is not None:
            return n, False
        now = time.monotonic()
        if done_at is not None and now - done_at >= EXIT_GRACE_S:
            return n, False
        if now >= deadline:
            return n, n is None
        time.sleep(_POLL_S)


def _written_bytes(log_path: str, png_path: Path) -> int | None:
    """The byte count of Chromium's "written" line for ``png_path`` once the file has that size."""
    try:
        with open(log_path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    for m in _WRITTEN.finditer(data):
        n = int(m.group(1))
        if Path(m.group(2).strip().decode("utf-8", "replace")) == png_path:
            try:
                if png_path.stat().st_size == n and n > 0:
                    return n
            except OSError:
                return None
    return None


def _nonempty(path: Path) -> bool:
    try:
        return path.stat().st_size > 0
    except OSError:
        return False


def _read_bytes(path: str) -> bytes:
    """The file's bytes, or none where it cannot be read."""
    try:
        with open(path, "rb") as f:
            return f.read()
    except OSError:
        return b""


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(data: bytes, n: int = 2000) -> str:
    return data.decode("utf-8", "replace")[-n:]
