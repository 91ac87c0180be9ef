"""Which code made a result: the git commit and the versions, computed once per process."""

from __future__ import annotations

import os
import platform
import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path

PACKAGES = ("ilctrack", "numpy", "scipy", "cvxpy", "pydantic")


@cache
def versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "unknown"
    return out


def _git(*args: str) -> subprocess.CompletedProcess | None:
    """Run git in the package's folder; None if git cannot be run. Its output (errors too)
    is captured, never shown. GIT_* variables of the caller (a hook's GIT_DIR, say) are
    dropped so they cannot point git elsewhere, and GIT_OPTIONAL_LOCKS=0 keeps
    ``git status`` from taking index.lock while someone commits in the same checkout."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("GIT_")}
    env["GIT_OPTIONAL_LOCKS"] = "0"
    try:
        return subprocess.run(
            ["git", *args],
            cwd=Path(__file__).resolve().parent,
            env=env,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            text=True,
            timeout=5,
        )
    except (OSError, subprocess.SubprocessError):
        return None


def git_commit() -> str | None:
    """The commit of the git checkout ilctrack is imported from; None when it is not
    imported from one. A copy installed into a virtualenv that sits inside some repository
    is not that repository's code, so the package's own files must be tracked by it."""
    tracked = _git("ls-files", "--error-unmatch", "--", "__init__.py")
    if tracked is None or tracked.returncode != 0:
        return None
    head = _git("rev-parse", "--verify", "HEAD")
    if head is None or head.returncode != 0:
        return None  # a repository without commits yet
    return head.stdout.strip() or None


def git_dirty(commit: str | None) -> bool | None:
    """Whether the checkout at ``commit`` (from :func:`git_commit`) has uncommitted changes
    (then the commit alone does not say which code ran); None without a commit."""
    if commit is None:
        return None
    status = _git("status", "--porcelain")
    if status is None or status.returncode != 0:
        return None
    return bool(status.stdout.strip())


@cache
def provenance() -> dict:
    """``git_commit``, ``git_dirty`` and ``versions``, asked once per process."""
    commit = git_commit()
    return {"git_commit": commit, "git_dirty": git_dirty(commit), "versions": versions()}
