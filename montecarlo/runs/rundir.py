"""A campaign's run directory: its default name, and the checks made before anything is written.

The default run directory is ``logs/<scenario name>-<UTC time>``, the scenario's name made a safe
single path component first (`safe_component`), so that no name (``../../x``, ``/etc``, a NUL)
places it outside ``logs/``.  `check_writable` and `check_resumable` turn an unwritable target
into one `UsageError` line before the campaign writes its first byte.
"""
import contextlib
import datetime as _dt
import os
import re
import sqlite3
from pathlib import Path

from ..errors import UsageError
from ..results.store import Store, store_path

__all__ = ["safe_component", "default_run_dir", "check_path_text", "check_writable", "check_resumable",
           "create_store"]

_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
_MAX_COMPONENT = 100  # characters of the scenario's name kept in the folder name (file systems allow 255 bytes)


def safe_component(name, fallback="scenario"):
    """``name`` as one safe path component: ASCII letters, digits and ``-_.`` kept, every other run
    of characters (``/``, spaces, NUL, ...) collapsed to one ``_``; no leading ``.``/``-``/``_`` (so
    never ``.``, ``..``, a hidden folder or something that reads as a flag); at most 100
    characters; ``fallback`` when nothing is left."""
    text = _UNSAFE.sub("_", str(name)).lstrip("._-")[:_MAX_COMPONENT]
    return text or fallback


def default_run_dir(scenario_name, root="logs"):
    """A fresh ``root/<safe name>-<UTC time>[-n]`` (absolute) that does not exist yet."""
    stamp = _dt.datetime.now(_dt.timezone.utc).strftime("%Y%m%dT%H%M%SZ")
    base = Path(os.path.abspath(root)) / f"{safe_component(scenario_name)}-{stamp}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def check_path_text(flag, path):
    """``path`` as an absolute `Path`; an empty path or a NUL character in it is a `UsageError` naming ``flag``."""
    text = os.fspath(path)
    if not text:
        raise UsageError(f"{flag}: an empty path (name the run directory)")
    if "\0" in text:
        raise UsageError(f"{flag} {text!r}: a path cannot contain a NUL character")
    return Path(os.path.abspath(text))


def _why_not_writable(folder):
    """Why ``folder`` (an existing directory) cannot be written, or None if it can."""
    if os.access(folder, os.W_OK | os.X_OK):
        return None
    try:
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return "read-only file system"
    except OSError:
        pass
    return "permission denied"


def check_writable(flag, run_dir):
    """Raise `UsageError` (naming ``flag``) unless a new campaign store can be created in
    ``run_dir``: the directory (or its nearest existing ancestor) must be a writable directory,
    and its store file must not exist as anything but a file."""
    run_dir = check_path_text(flag, run_dir)
    try:
        if run_dir.exists() and not run_dir.is_dir():
            raise UsageError(f"{flag} {str(run_dir)!r} exists and is not a directory")
        store = store_path(run_dir)
        if store.exists() and not store.is_file():
            raise UsageError(f"{flag} {str(run_dir)!r}: {str(store)!r} exists and is not a campaign store file")
        folder = store.parent
        while not folder.exists():
            folder = folder.parent
        if not folder.is_dir():
            raise UsageError(f"{flag} {str(run_dir)!r}: {str(folder)!r} is not a directory")
        why = _why_not_writable(folder)
        if why:
            raise UsageError(f"{flag} {str(run_dir)!r}: cannot write in {str(folder)!r} ({why})")
    except OSError as exc:  # a name too long, a loop of links, ...
        raise UsageError(f"{flag} {str(run_dir)!r}: {exc.strerror or exc}") from None
    return run_dir


def check_resumable(run_dir):
    """Raise `UsageError` unless the existing store of ``run_dir`` can be written (its file and
    its folder, where SQLite keeps its ``-wal``/``-shm`` files); read-only media fail here."""
    store = store_path(run_dir)
    why = _why_not_writable(store.parent)
    if why is None and not os.access(store, os.W_OK):
        why = "the file is read-only"
    if why:
        raise UsageError(f"--resume: the store {str(store)!r} cannot be written ({why}); copy the run "
                         "directory somewhere writable to resume it")


def create_store(run_dir):
    """``Store(run_dir, create=True)``; a failure the checks could not foresee (a special file
    system, a full disk) is a `UsageError` naming ``--out``, and the folders made for it are removed."""
    run_dir = Path(run_dir)
    made = [p for p in (run_dir, *run_dir.parents) if not p.exists()]  # deepest first
    try:
        return Store(run_dir, create=True)
    except (OSError, sqlite3.Error) as exc:
        for folder in made:
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise UsageError(f"--out {str(run_dir)!r}: cannot create the campaign store: {exc}") from None
