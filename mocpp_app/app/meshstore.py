"""Uploaded meshes kept beside the sessions, by content hash, so a session made on an upload reopens.

`<sessions>/meshes/<sha256>.<ext>` holds the uploaded bytes exactly (the run file's structure.sha256
is the hash of those bytes, so a reopened session finds its mesh by it), and `<sha256>.json` the name
it was uploaded under. Writes are atomic; only files within the upload limit are ever kept, and
only names that are a sha256 and a known mesh suffix are ever read.
"""

from __future__ import annotations

import contextlib
import hashlib
import re
from pathlib import Path

from mocpp_app.app.mesh_parse import read_mesh_bytes
from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import MAX_UPLOAD_BYTES, MESH_SUFFIXES, Structure
from mocpp_app.runs import read_json, write_bytes_atomic, write_json_atomic

SHA = re.compile(r"^[0-9a-f]{64}$")


class MeshStore:
    """The uploaded meshes of one sessions folder."""

    def __init__(self, sessions_root: str | Path, max_bytes: int = MAX_UPLOAD_BYTES) -> None:
        self.root = Path(sessions_root) / "meshes"
        self.max_bytes = int(max_bytes)

    def keep(self, data: bytes, filename: str, name: str) -> str:
        """Store an upload (once per content); returns its sha256. MocppError if it cannot be kept."""
        suffix = Path(filename).suffix.lower()
        if suffix not in MESH_SUFFIXES:
            raise MocppError(f"{filename}: unsupported mesh type")
        if len(data) > self.max_bytes:
            raise MocppError(f"{filename}: over the upload limit; not kept")
        sha = hashlib.sha256(data).hexdigest()
        path = self.root / f"{sha}{suffix}"
        try:
            if not path.is_file() or path.stat().st_size != len(data):
                write_bytes_atomic(path, data)
            write_json_atomic(self.root / f"{sha}.json", {"name": name, "filename": filename})
        except (OSError, MocppError) as exc:
            raise MocppError(f"cannot keep the uploaded mesh in {self.root} ({exc})") from None
        return sha

    def _file(self, sha: str) -> Path | None:
        if not isinstance(sha, str) or not SHA.match(sha) or not self.root.is_dir():
            return None
        for suffix in MESH_SUFFIXES:
            path = self.root / f"{sha}{suffix}"
            if path.is_file() and not path.is_symlink():
                return path
        return None

    def name_of(self, sha: str) -> str:
        with contextlib.suppress(MocppError, OSError):
            info = read_json(self.root / f"{sha}.json", "mesh note")
            name = info.get("name")
            if isinstance(name, str) and name.strip():
                return name.strip()[:80]
        return f"upload-{sha[:8]}"

    def has(self, sha: str) -> bool:
        return self._file(sha) is not None

    def load(self, sha: str, **read: str) -> Structure:
        """The kept mesh with this hash, re-read and checked against the hash; `read` (units, up_axis)
        says how to read it, as it did for the upload. Big files are parsed in a child process
        (mesh_parse), so reopening one does not grow the server."""
        path = self._file(sha)
        if path is None:
            raise MocppError(f"no kept upload with sha256 {str(sha)[:12]}…")
        if path.stat().st_size > self.max_bytes:
            raise MocppError(f"kept upload {sha[:12]}… is over the upload limit; not loaded")
        data = path.read_bytes()
        if hashlib.sha256(data).hexdigest() != sha:
            raise MocppError(f"kept upload {sha[:12]}… does not match its hash (changed on disk); not loaded")
        name = self.name_of(sha)
        return read_mesh_bytes(data, path.name, name=name, source=f"upload:{name}", **read)

    def list(self) -> list[str]:
        """sha256 of every kept upload (oldest first)."""
        if not self.root.is_dir():
            return []
        found = []
        for path in self.root.iterdir():
            stem, suffix = path.stem, path.suffix.lower()
            if SHA.match(stem) and suffix in MESH_SUFFIXES and path.is_file() and not path.is_symlink():
                with contextlib.suppress(OSError):
                    found.append((path.stat().st_mtime, stem))
        return [sha for _, sha in sorted(found)]
