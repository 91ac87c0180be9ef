"""Starting a session that can be moved: every file the config refers to is copied in, and
the session appears whole or not at all.

:func:`start` builds the session in a hidden folder beside the one asked for
(``.<name>.partial-<pid>``), copies the files the config names (``reference.path`` of a
``csv`` reference, ``disturbance.repeating.file``, ``controller.output_bounds.file``) into
its ``files/`` folder, writes the session there with those paths relative to the session
(``files/ref.csv``: a session's ``config.yaml`` is read relative to its own folder), and
renames it to the folder asked for only once everything is written. A session folder can
then be moved or renamed, to another computer too, and resumed; an init cut short (a full
disk, Ctrl-C, a kill) leaves at most a hidden partial folder, never a folder that ``learn
init`` or ``learn step`` would take for a session.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import yaml

from ilctrack.sessions.exchange import SessionError
from ilctrack.sessions.guard import FILES_DIR, LOCK_FILE, seal

# (section, inner section or None, key): every file a config may name
_REFERRED = (
    ("reference", None, "path"),
    ("disturbance", "repeating", "file"),
    ("controller", "output_bounds", "file"),
)


def _node(data: dict, section: str, inner: str | None):
    node = data.get(section)
    if inner is not None and isinstance(node, dict):
        node = node.get(inner)
    return node if isinstance(node, dict) else None


def referred_files(data: dict) -> list[tuple[dict, str, Path]]:
    """The files a config (as data) names: ``(node, key, path)`` for each."""
    found = []
    for section, inner, key in _REFERRED:
        node = _node(data, section, inner)
        if node is not None and isinstance(node.get(key), str) and node[key]:
            found.append((node, key, Path(node[key])))
    return found


def start(cfg, folder: Path, *, clip: bool = False):
    """:func:`ilctrack.sessions.session.init` into a hidden partial folder, with the config's
    files copied in, renamed to ``folder`` at the end. Returns what ``init`` returns, with
    the issued file's path in ``folder``."""
    from ilctrack.config.load import ConfigError, validate
    from ilctrack.results.metrics import config_dump
    from ilctrack.sessions import session as sessions

    folder = Path(folder)
    if folder.exists() and (not folder.is_dir() or any(folder.iterdir())):
        raise SessionError(f"{folder}: exists and is not empty; a session starts in a new folder")
    folder.parent.mkdir(parents=True, exist_ok=True)
    partial = folder.parent / f".{folder.name}.partial-{os.getpid()}"
    staged = partial.with_name(partial.name + ".files")  # the copies, until init is done
    for old in (partial, staged):
        if old.exists():
            shutil.rmtree(old)
    partial.mkdir()
    try:
        data = config_dump(cfg)
        relative: list[tuple[dict, str, str]] = []
        used: set[str] = set()
        for node, key, path in referred_files(data):
            name = path.name
            while name in used:  # two files of one name from two folders
                name = f"{len(used)}-{path.name}"
            used.add(name)
            staged.mkdir(exist_ok=True)
            try:
                shutil.copyfile(path, staged / name)
            except OSError as exc:
                raise SessionError(
                    f"{key}: cannot copy {path} into the session: {exc.strerror or exc}"
                ) from None
            node[key] = str((staged / name).resolve())
            relative.append((node, key, f"{FILES_DIR}/{name}"))
        if relative:  # the session's config reads the copies
            try:
                cfg = validate(data, str(folder / "config.yaml"))
            except ConfigError as exc:
                raise SessionError(str(exc)) from None
        issued, warnings = sessions.init(cfg, partial, clip=clip)
        (partial / LOCK_FILE).touch()  # there from the start: a step adds no file to a refusal
        if relative:
            os.replace(staged, partial / FILES_DIR)
            for node, key, name in relative:
                node[key] = name
            sessions._write_atomic(partial / "config.yaml", yaml.safe_dump(data, sort_keys=False))
            meta_path = partial / sessions.SESSION_FILE
            meta = json.loads(meta_path.read_text())
            meta["files"].pop("config.yaml")  # recorded again, as rewritten
            sessions._write_atomic(
                meta_path, json.dumps(seal(partial, meta), indent=2, allow_nan=False) + "\n"
            )
        try:
            os.replace(partial, folder)  # an empty folder is replaced; any other is refused
        except OSError as exc:
            raise SessionError(
                f"{folder}: cannot create the session there: {exc.strerror or exc}"
            ) from None
    except BaseException:
        for left in (partial, staged):
            shutil.rmtree(left, ignore_errors=True)
        raise
    return type(issued)(folder / issued.path.name, issued.kind, issued.trial), warnings
