"""Parse uploaded mesh bytes in a short-lived subprocess, so the server's memory does not grow.

Parsing an ASCII STL (or OBJ, PLY text) builds Python objects several times the file's size that
the allocator does not give back: a 60 MB upload left the server 0.65 GB bigger for good. The child
reads the bytes from stdin, runs the same `structure_from_bytes` (validation, units, up axis,
inside-out bodies), and sends back only the finished arrays (pickled: the child is our own
process, started here); it then exits and takes the transient memory with it. A bad mesh gives
the same one-line MocppError as in-process parsing.

Run as `python -m mocpp_app.app.mesh_parse FILENAME NAME SOURCE UNITS UP_AXIS MAX_BYTES`.
"""

from __future__ import annotations

import dataclasses
import os
import pickle
import subprocess
import sys

from mocpp_app.errors import MocppError
from mocpp_app.geometry.structure import MAX_UPLOAD_BYTES, Structure

INPROCESS_MAX_BYTES = 1 << 20  # smaller files parse in the server (transient memory of a few MB)
PARSE_TIMEOUT_S = 600.0  # a 64 MiB ASCII STL parses in well under a minute on a loaded 2-core host
_FIELDS = [f.name for f in dataclasses.fields(Structure)]


def read_mesh_bytes(
    data: bytes,
    filename: str,
    name: str | None = None,
    source: str = "",
    units: str = "m",
    up_axis: str = "z",
    max_bytes: int = MAX_UPLOAD_BYTES,
) -> Structure:
    """How the workbench reads an upload: in the server when it is small (a subprocess costs a
    second or two of start-up), else in a child process (parse_mesh_bytes)."""
    if len(data) <= INPROCESS_MAX_BYTES:
        from mocpp_app.geometry.structure import structure_from_bytes

        return structure_from_bytes(data, filename, name, source, units, up_axis, max_bytes)
    return parse_mesh_bytes(data, filename, name, source, units, up_axis, max_bytes)


def parse_mesh_bytes(
    data: bytes,
    filename: str,
    name: str | None = None,
    source: str = "",
    units: str = "m",
    up_axis: str = "z",
    max_bytes: int = MAX_UPLOAD_BYTES,
    timeout_s: float = PARSE_TIMEOUT_S,
) -> Structure:
    """`structure_from_bytes(data, filename, ...)` computed in a child process (same result, same
    one-line errors); the server keeps only the parsed arrays."""
    if len(data) > max_bytes:  # refused before anything is started
        raise MocppError(f"{filename}: {len(data)} bytes is over the {max_bytes} byte limit")
    args = [filename, name or "", source, units, up_axis, str(int(max_bytes))]
    cmd = [sys.executable, "-m", "mocpp_app.app.mesh_parse", *args]
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    try:
        done = subprocess.run(cmd, input=data, capture_output=True, timeout=timeout_s, env=env, check=False)
    except subprocess.TimeoutExpired:
        raise MocppError(f"{filename}: reading the mesh took over {timeout_s:.0f} s; not loaded") from None
    except OSError as exc:
        raise MocppError(f"{filename}: cannot start the mesh reader ({exc})") from None
    if done.returncode != 0:
        lines = done.stderr.decode("utf-8", "replace").strip().splitlines()
        why = lines[-1] if lines else f"the mesh reader exited with code {done.returncode}"
        if done.returncode < 0:
            why = f"the mesh reader was killed by signal {-done.returncode} (out of memory?)"
        raise MocppError(why.removeprefix("mocpp: error: ")[:300])
    fields, cached = pickle.loads(done.stdout)
    structure = Structure(**fields)
    structure.__dict__.update(cached)  # cached properties the reader already knew (closed_outward)
    return structure


def _main(argv: list[str]) -> int:
    from mocpp_app.geometry.structure import structure_from_bytes

    filename, name, source, units, up_axis, max_bytes = argv
    data = sys.stdin.buffer.read()
    try:
        s = structure_from_bytes(
            data, filename, name=name or None, source=source, units=units, up_axis=up_axis,
            max_bytes=int(max_bytes),
        )  # fmt: skip
    except MocppError as exc:
        print(f"mocpp: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - one line for the page, whatever went wrong
        why = f"{filename}: unreadable mesh ({type(exc).__name__}: {exc})".splitlines()[0][:300]
        print(f"mocpp: error: {why}", file=sys.stderr)
        return 2
    fields = {k: getattr(s, k) for k in _FIELDS}
    cached = {k: s.__dict__[k] for k in ("closed_outward",) if k in s.__dict__}
    sys.stdout.buffer.write(pickle.dumps((fields, cached), protocol=pickle.HIGHEST_PROTOCOL))
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
