"""Headless Chromium screenshots of a local HTML file (the meshcat scene check).

The flags are the ones measured to render WebGL in software on a machine with no display and no
GPU (``../shared/NOTES.md``): SwiftShader through ``--enable-unsafe-swiftshader`` (not
``--use-gl=swiftshader``, which gives a blank page), a fresh profile directory per run, no network
services, and a virtual-time budget so that a page that keeps animating still gets its screenshot.
"""
from __future__ import annotations

import os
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
    timeout_s : wall-clock limit (default budget + 90 s).

    Raises :class:`ChromiumNotFound` if there is no Chromium, ``FileNotFoundError`` if the page
    does not exist, ``RuntimeError`` (with Chromium's stderr) if no screenshot was written.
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
    with tempfile.TemporaryDirectory(prefix="cdsm-chromium-") as profile:
        cmd = [exe, *FLAGS, f"--user-data-dir={profile}", f"--window-size={w},{h}",
               f"--virtual-time-budget={int(budget_ms)}", f"--screenshot={png_path}",
               url]
        t0 = time.perf_counter()
        # own process group: Chromium forks zygote/renderer/GPU helpers; on a timeout the whole
        # group (and only it) is killed so that no helper outlives the call
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            out, err = proc.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            _kill_group(proc)
            out, err = proc.communicate()
            raise RuntimeError(f"chromium did not finish within {timeout:.0f} s rendering "
                               f"{html_path}; stderr tail:\n{_tail(err)}") from None
        except BaseException:
            _kill_group(proc)
            proc.communicate()
            raise
        finally:
            _kill_group(proc)  # helpers left behind by a finished browser, if any
        elapsed = time.perf_counter() - t0
    if not png_path.is_file() or png_path.stat().st_size == 0:
        raise RuntimeError(f"chromium (exit code {proc.returncode}, {elapsed:.1f} s) wrote no "
                           f"screenshot of {html_path}; stderr tail:\n{_tail(err)}")
    return png_path


def _kill_group(proc: subprocess.Popen) -> None:
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _tail(data: bytes, n: int = 2000) -> str:
    return data.decode("utf-8", "replace")[-n:]
