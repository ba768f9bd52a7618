"""The Rerun viewer: open a recording, or render it headless to a picture.

The viewer is the ``rerun`` binary shipped in the rerun-sdk wheel (``rerun_cli/rerun``), started
directly (not through the ``rerun`` Python wrapper script, which leaves its child running when it
is killed) in its own process group, so that it can be cleaned up as a whole.

Headless screenshots (``rerun --headless ... --screenshot-to FILE.png REC.rrd``) need a Vulkan
device; on a CPU-only Linux machine Mesa's lavapipe (Debian: ``mesa-vulkan-drivers``) provides one.
Without it `screenshot` raises `ScreenshotUnavailable` at once (no ICD file) or as soon as the
binary reports its failure, and never waits longer than its timeout.  On lavapipe the viewer warns
"Software rasterizer detected" (log targets ``egui_wgpu`` and ``re_renderer::context``) and shows
the warning as a notification over the plots; the headless viewer runs with those two targets
logging errors only (`VIEWER_LOG_FILTER`), so the picture carries no notice.

`screenshot` with ``step`` pictures one moment: the time cursor held at that step and the scene
framed on the vehicle and a constraint (`montecarlo.recording.focus`).
"""
import glob
import importlib.util
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from . import scene
from .focus import focused_copy
from .rerun_blueprint import COLUMN_SHARES

_ANSI = re.compile(r"\x1b\[[0-9;]*[A-Za-z]")
# added to RUST_LOG for the headless viewer: the software-rasterizer warnings (which the viewer also
# shows as a notification over the plots) are dropped; errors still reach the log
VIEWER_LOG_FILTER = "egui_wgpu=error,re_renderer::context=error"
_ICD_DIRS = ("/etc/vulkan/icd.d", "/usr/local/etc/vulkan/icd.d", "/usr/share/vulkan/icd.d",
             "/usr/local/share/vulkan/icd.d")


class ScreenshotUnavailable(RuntimeError):
    """No screenshot could be taken; ``str(exc)`` is a one-line reason."""


class ViewerLaunch:
    """Result of `open_viewer`: true if the viewer runs; ``reason`` says why not."""

    def __init__(self, ok, reason="", process=None):
        self.ok, self.reason, self.process = bool(ok), reason, process

    def __bool__(self):
        return self.ok

    def __repr__(self):
        return f"ViewerLaunch(ok={self.ok}, reason={self.reason!r})"


def rerun_binary():
    """Path of the real viewer binary inside the installed rerun-sdk (``RERUN_CLI_PATH`` overrides)."""
    env = os.environ.get("RERUN_CLI_PATH")
    if env:
        return Path(env) if Path(env).exists() else None
    spec = importlib.util.find_spec("rerun_cli")
    if spec is None or not spec.submodule_search_locations:
        return None
    root = Path(list(spec.submodule_search_locations)[0])
    exe = ".exe" if sys.platform.startswith("win") else ""
    candidates = [root / "Rerun.app" / "Contents" / "MacOS" / "Rerun"] if sys.platform == "darwin" else []
    candidates.append(root / ("rerun" + exe))
    for c in candidates:
        if c.is_file() and os.access(c, os.X_OK):
            return c
    return None


def vulkan_icd_files():
    """Vulkan ICD manifests the loader would find (Linux); ``VK_ICD_FILENAMES``/``VK_DRIVER_FILES`` win."""
    env = os.environ.get("VK_DRIVER_FILES") or os.environ.get("VK_ICD_FILENAMES")
    if env:
        return [p for p in env.split(os.pathsep) if p and os.path.isfile(p)]
    dirs = list(_ICD_DIRS)
    for base in (os.environ.get("XDG_DATA_DIRS") or "").split(os.pathsep):
        if base:
            dirs.append(os.path.join(base, "vulkan", "icd.d"))
    home = os.environ.get("XDG_DATA_HOME") or os.path.expanduser("~/.local/share")
    dirs.append(os.path.join(home, "vulkan", "icd.d"))
    files = []
    for d in dirs:
        files += sorted(glob.glob(os.path.join(d, "*.json")))
    return files


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_unreaped(proc, timeout):
    """Wait for ``proc`` to exit without reaping it (its pid, hence its group id, stays reserved)."""
    if not hasattr(os, "waitid"):
        proc.wait(timeout=timeout)
        return
    end = time.monotonic() + timeout
    while os.waitid(os.P_PID, proc.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is None:
        if time.monotonic() > end:
            raise subprocess.TimeoutExpired(proc.args, timeout)
        time.sleep(0.02)


def _kill_group(proc):
    """SIGKILL the process group of ``proc`` (started with ``start_new_session``) and reap it."""
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        pass


_analytics_done = False


def _disable_analytics(binary):
    global _analytics_done
    if _analytics_done:
        return
    try:
        subprocess.run([str(binary), "analytics", "disable"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                       timeout=15, check=False)
    except (OSError, subprocess.TimeoutExpired):
        pass
    _analytics_done = True


def _failure_reason(output, rc):
    """One line out of the viewer's output that says why it failed."""
    lines = [_ANSI.sub("", l).strip() for l in output.splitlines()]
    lines = [l for l in lines if l]
    for pat in ("panicked at", "Failed to get render context", "No suitable", "adapter", "Vulkan", "ERROR",
                "error:", "Error"):
        for l in lines:
            if pat in l and "Troubleshooting" not in l:
                if l.startswith("thread ") and "panicked at" in l:
                    # "thread 'main' panicked at 'msg'" (older) or "... panicked at file:line:" + message next
                    i = lines.index(l)
                    msg = re.search(r"panicked at '([^']*)'", l)
                    l = msg.group(1) if msg else (lines[i + 1] if i + 1 < len(lines) else l)
                return f"rerun viewer failed (exit {rc}): {l[:200]}"
    return f"rerun viewer failed (exit {rc}){': ' + lines[-1][:200] if lines else ''}"


def _viewer_env():
    """The headless viewer's environment: no Rust backtraces, warnings logged (``RUST_LOG``, default
    ``warn``) except the software-rasterizer notices (`VIEWER_LOG_FILTER`)."""
    return dict(os.environ, RUST_BACKTRACE="0", RUST_LOG=f"{os.environ.get('RUST_LOG') or 'warn'},{VIEWER_LOG_FILTER}")


def _focus_bounds(bounds):
    """``(xmin, xmax, ymin, ymax)`` as ``(x_range, y_range)``, checked."""
    try:
        xmin, xmax, ymin, ymax = (float(v) for v in bounds)
    except (TypeError, ValueError):
        raise ValueError(f"bounds must be (xmin, xmax, ymin, ymax), got {bounds!r}") from None
    if not (xmin < xmax and ymin < ymax):
        raise ValueError(f"bounds must have xmin < xmax and ymin < ymax, got {bounds!r}")
    return [xmin, xmax], [ymin, ymax]


def screenshot(rrd_path, png_path, timeout=60, size="1600x900", check_icd=True, step=None, constraint=None,
               bounds=None):
    """Render ``rrd_path`` with the headless viewer into ``png_path``; returns the PNG's path.

    Without ``step``: the recording as saved (its default blueprint: the whole episode, the time
    cursor at the last step).  With ``step`` (an int): the moment ``step``, the time cursor held
    there and the scene framed on ``bounds`` ``(xmin, xmax, ymin, ymax)`` in world metres, or, by
    default, on the vehicle at that step and the state constraint named ``constraint``
    (``"obstacle<i>"``, ``"moving<j>"``; other names or None: the vehicle alone; see
    `montecarlo.recording.focus.focus_bounds`).  A focused copy of the recording is rendered; the
    file ``rrd_path`` is left as it is.

    Raises `ScreenshotUnavailable` (one-line reason) when the binary is missing, no Vulkan device
    exists, the recording cannot be focused, or the viewer fails or does not finish within
    ``timeout`` seconds (its whole process group is killed).  ``size`` is in logical points; the PNG
    has the viewer's pixels per point.  A screenshot that shows almost none of the scene's colours
    (`scene_share`) is taken again, up to three times, and the one with most of them is kept.
    """
    rrd_path, png_path = Path(rrd_path), Path(png_path)
    if not rrd_path.is_file():
        raise ScreenshotUnavailable(f"no recording at {rrd_path}")
    if step is None:
        return _render(rrd_path, png_path, timeout, size, check_icd)
    with tempfile.TemporaryDirectory(prefix="cilqg-focus-") as tmp:
        focused = Path(tmp) / rrd_path.name
        try:
            focused_copy(rrd_path, focused, int(step), constraint,
                         None if bounds is None else _focus_bounds(bounds))
        except (LookupError, ValueError, OSError, RuntimeError) as exc:
            raise ScreenshotUnavailable(f"cannot focus {rrd_path.name} on step {step}: {exc}") from None
        return _render(focused, png_path, timeout, size, check_icd)


#: Colours the scene draws (`scene`: obstacles, margins, plan, moving obstacles, a collision).  Counted in
#: the scene's panel alone (the left `rerun_blueprint.COLUMN_SHARES` of the width; the plots beside it use
#: some of them too), a screenshot with fewer than `SCENE_MIN_SHARE` of the image's pixels in them was
#: taken before the viewer had drawn the scene (seen once in the test suite: 396 obstacle pixels where
#: 24,902 are usual; a dynamic episode's whole scene has about 1,700 at 2 pixels per point), and is taken
#: again, up to three times in all; the one with most scene pixels is kept.
SCENE_RGB = (scene.OBSTACLE_RGB, scene.MARGIN_RGB, scene.PLAN_RGB, scene.PLAN_ELLIPSE_RGB, scene.MOVING_RGB,
             scene.MOVING_PRED_RGB, scene.COLLISION_RGB)
SCENE_MIN_SHARE = 1e-4
SCENE_RGB_TOL = 12


def scene_share(png_path):
    """The share of ``png_path``'s pixels that lie in the scene's panel and within `SCENE_RGB_TOL` of a
    colour of `SCENE_RGB`."""
    import numpy as np
    from PIL import Image
    img = np.asarray(Image.open(png_path).convert("RGB")).astype(np.int16)
    width = img.shape[1] * COLUMN_SHARES[0] // sum(COLUMN_SHARES)
    panel = img[:, :width]
    hit = np.zeros(panel.shape[:2], dtype=bool)
    for rgb in SCENE_RGB:
        hit |= np.all(np.abs(panel - np.array(rgb, dtype=np.int16)) <= SCENE_RGB_TOL, axis=-1)
    return float(hit.sum()) / (img.shape[0] * img.shape[1])


def _render(rrd_path, png_path, timeout, size, check_icd):
    """`screenshot` of the recording file ``rrd_path`` as it is."""
    binary = rerun_binary()
    if binary is None:
        raise ScreenshotUnavailable("rerun viewer binary not found in the installed rerun-sdk (rerun_cli)")
    if check_icd and sys.platform.startswith("linux") and not vulkan_icd_files():
        raise ScreenshotUnavailable("no Vulkan driver (no ICD manifest in /usr/share/vulkan/icd.d; "
                                    "Debian: apt-get install mesa-vulkan-drivers)")
    _disable_analytics(binary)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    tmp = png_path.with_name(png_path.stem + ".part.png")
    env = _viewer_env()
    deadline = time.monotonic() + timeout
    attempts, best = 0, -1.0
    while True:
        attempts += 1
        # the recording goes in on stdin ("-"): a file path would be registered with the viewer's
        # catalog and its chunks fetched on demand, and the screenshot, taken a fixed number of
        # frames after start, then often shows only the static data
        cmd = [str(binary), "--headless", "--bind", "127.0.0.1", "--port", str(_free_port()),
               "--window-size", size, "--screenshot-to", str(tmp), "-"]
        with tempfile.TemporaryFile() as log, open(rrd_path, "rb") as data:
            proc = subprocess.Popen(cmd, stdin=data, stdout=log, stderr=subprocess.STDOUT, env=env,
                                    start_new_session=True)
            try:
                _wait_unreaped(proc, max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                _kill_group(proc)
                tmp.unlink(missing_ok=True)
                raise ScreenshotUnavailable(f"rerun viewer did not finish within {timeout:g} s (killed)") from None
            except BaseException:
                _kill_group(proc)
                raise
            _kill_group(proc)  # whatever it left behind in its group; reaps the leader
            rc = proc.returncode
            log.seek(0)
            output = log.read().decode(errors="replace")
        if rc == 0 and tmp.is_file() and tmp.stat().st_size > 0:
            share = scene_share(tmp)
            if share > best:
                os.replace(tmp, png_path)
                best = share
            tmp.unlink(missing_ok=True)
            if best >= SCENE_MIN_SHARE or attempts >= 3 or time.monotonic() >= deadline:
                return png_path
            continue  # drawn before the recording was: once more
        tmp.unlink(missing_ok=True)
        if best >= 0.0:  # a later attempt failed: keep the screenshot an earlier one took
            return png_path
        if "Address already in use" in output and attempts < 3 and time.monotonic() < deadline:
            continue  # the free port was taken in between
        raise ScreenshotUnavailable(_failure_reason(output, rc))


def open_viewer(rrd_path, wait=1.5):
    """Start the Rerun viewer on ``rrd_path`` (detached); a false `ViewerLaunch` with ``reason`` if it cannot."""
    rrd_path = Path(rrd_path)
    if not rrd_path.is_file():
        return ViewerLaunch(False, f"no recording at {rrd_path}")
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return ViewerLaunch(False, "no display (DISPLAY and WAYLAND_DISPLAY are unset)")
    binary = rerun_binary()
    if binary is None:
        return ViewerLaunch(False, "rerun viewer binary not found in the installed rerun-sdk (rerun_cli)")
    _disable_analytics(binary)
    log = tempfile.TemporaryFile()
    try:
        proc = subprocess.Popen([str(binary), str(rrd_path)], stdin=subprocess.DEVNULL, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)
    except OSError as exc:
        log.close()
        return ViewerLaunch(False, f"cannot start the rerun viewer: {exc}")
    try:
        rc = proc.wait(timeout=wait)
    except subprocess.TimeoutExpired:
        log.close()
        return ViewerLaunch(True, "", proc)  # still running: the window is up
    log.seek(0)
    output = log.read().decode(errors="replace")
    log.close()
    if rc == 0:  # handed the file to an already running viewer
        return ViewerLaunch(True, "", None)
    return ViewerLaunch(False, _failure_reason(output, rc))
