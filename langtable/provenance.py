"""Which code made a result: the package version, the git commit, and uncommitted changes."""

from __future__ import annotations

import subprocess
from pathlib import Path

import langtable

REPO = Path(__file__).resolve().parents[1]


def code_version(paths: tuple[str, ...] = ()) -> dict:
    """{"langtable": version, "git_commit": sha or None, "git_dirty": bool or None}.

    git_dirty says whether tracked files under `paths` (all tracked files when empty) have
    uncommitted changes: then the commit alone does not pin the code. None outside a checkout.
    """
    out = {"langtable": langtable.__version__, "git_commit": None, "git_dirty": None}
    try:
        r = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, timeout=10)
        if r.returncode == 0:
            out["git_commit"] = r.stdout.strip()
            r = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", *paths],
                               cwd=REPO, capture_output=True, text=True, timeout=10)
            out["git_dirty"] = bool(r.stdout.strip()) if r.returncode == 0 else None
    except (OSError, subprocess.SubprocessError):
        pass
    return out
