"""Which code made a result: the package version and, in a git checkout, the commit (with '+changes'
when tracked files differ from it). Run files carry it, so a report can say which commits made its
runs and a published experiment can be checked against the code that claims to reproduce it."""

from __future__ import annotations

import subprocess
from functools import cache
from pathlib import Path

from mocpp_app import __version__

PROJECT = Path(__file__).resolve().parent.parent


def git_output(*cmd: str) -> str:
    """stdout of `git cmd` in the project folder, '' where git or the checkout is missing."""
    try:
        out = subprocess.run(["git", *cmd], cwd=PROJECT, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return ""
    return out.stdout.strip() if out.returncode == 0 else ""


def commit_stamp(ignore: tuple[str, ...] = ()) -> str | None:
    """Short commit hash, with '+changes' when tracked files (other than those ending in `ignore`)
    differ from it; None unless the package sits in a checkout's root (an installed wheel may sit in
    a virtualenv inside some other repository, whose commit says nothing about it)."""
    head = git_output("rev-parse", "--short", "HEAD") if (PROJECT / ".git").exists() else ""
    if not head:
        return None
    status = git_output("status", "--porcelain", "--untracked-files=no").splitlines()
    dirty = [line for line in status if not line.endswith(ignore)]
    return head + ("+changes" if dirty else "")


@cache
def software() -> dict[str, str | None]:
    """{"mocpp": version, "commit": commit_stamp()}, looked up once per process."""
    return {"mocpp": __version__, "commit": commit_stamp()}
