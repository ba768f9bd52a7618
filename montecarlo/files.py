"""Output files: written whole or not at all, into places checked up front.

`atomic_write` and `PartFile`: a file is written under a temporary name and renamed when complete.

A killed process leaves a temporary file (``.NAME.PID.tmp``, or ``NAME.part`` for recordings that
stream), never a half-written file under the final name.  The rename is atomic; there is no fsync
(durability across an operating-system crash is not promised).

`writable_folder` and `writable_file` check an output path a command was given before it does any
work: a path it cannot write is the user's mistake, a `montecarlo.errors.UsageError` naming the
flag (one line, exit status 2).  The checks create nothing: the nearest existing folder must
accept a new file, tried for real with a temporary file removed at once (permission bits do not
tell: root bypasses them, but not a read-only mount or ``/proc``).
"""
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path

from .errors import UsageError

__all__ = ["atomic_write", "PartFile", "writable_folder", "writable_file", "png_file"]


@contextmanager
def atomic_write(path, mode="w", **open_kw):
    """``with atomic_write(path, "wb") as fh:`` writes ``path`` under a temporary name in the same
    folder and renames it only when the block ends without an exception."""
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{os.getpid()}.tmp")
    try:
        with open(tmp, mode, **open_kw) as fh:
            yield fh
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


class PartFile:
    """``<path>.part`` while a writer streams into it; renamed to ``<path>`` on `commit`, removed on
    `discard` (for writers that own the file handle, such as the Rerun SDK)."""

    def __init__(self, path):
        self.path = Path(path)
        self.part = self.path.with_name(self.path.name + ".part")
        self.path.parent.mkdir(parents=True, exist_ok=True)

    def commit(self):
        if not self.part.exists():
            raise RuntimeError(f"recording {self.part} was not written")
        os.replace(self.part, self.path)

    def discard(self):
        try:
            self.part.unlink()
        except FileNotFoundError:
            pass


def _existing_ancestor(path):
    """``path`` or the nearest of its parents that exists."""
    path = os.path.abspath(path)
    while not os.path.exists(path):
        parent = os.path.dirname(path)
        if parent == path:
            break
        path = parent
    return path


def _accepts_files(folder, shown):
    """`UsageError` (message starting with ``shown``) unless ``folder`` is, or can be created as, a
    folder that accepts new files."""
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UsageError(f"{shown}: {folder} exists and is not a folder")
    base = _existing_ancestor(folder)
    if not os.path.isdir(base):
        raise UsageError(f"{shown}: {base} is not a folder")
    try:
        with tempfile.NamedTemporaryFile(dir=base, prefix=".write-check-"):
            pass
    except OSError as err:
        what = f"a file in {base}" if base == os.path.abspath(folder) else f"{folder} in {base}"
        raise UsageError(f"{shown}: cannot create {what} ({err.strerror or err})") from None


def writable_folder(folder, flag):
    """`UsageError` naming ``flag`` unless ``folder`` is, or can be created as, a folder that accepts
    new files."""
    _accepts_files(folder, f"{flag} {folder}")


def writable_file(path, flag):
    """`UsageError` naming ``flag`` unless ``path`` names a file that can be written (replaced if it
    exists): not a folder, in a folder that is, or can be created as, one that accepts new files."""
    if os.path.isdir(path):
        raise UsageError(f"{flag} {path}: is a folder, not a file")
    _accepts_files(os.path.dirname(os.path.abspath(path)), f"{flag} {path}")


def png_file(path, flag):
    """`UsageError` naming ``flag`` unless ``path`` names a PNG image that can be written: a name, ending
    in ``.png`` (what is written is PNG data, whatever the name says), that `writable_file` accepts."""
    if not path:
        raise UsageError(f"{flag}: an empty file name (give FILE.png)")
    if not path.lower().endswith(".png"):
        raise UsageError(f"{flag} {path}: the picture is a PNG image, so its name must end in .png")
    writable_file(path, flag)
