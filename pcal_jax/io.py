"""Files written so that nothing is ever half there: atomic writes, checked archives, hashes.

Everything the project persists (data caches, checkpoints, sweep results) goes through
these few functions, so a process killed at any moment leaves either the old file or the
new one, never a truncated one, and a corrupted file is detected instead of used.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import io
import json
import os
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Mapping

import numpy as np

__all__ = [
    "atomic_write_bytes",
    "atomic_write_text",
    "atomic_write_json",
    "append_line",
    "save_arrays",
    "load_arrays",
    "CorruptFileError",
    "file_lock",
    "sha256_bytes",
    "sha256_file",
    "config_hash",
]


class CorruptFileError(OSError):
    """A file exists but is truncated, fails its checksum or is not in the expected format."""


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` via a temporary file in the same folder and ``os.replace``.

    ``os.replace`` is atomic on POSIX within one file system, and the data is fsync'd before
    the rename, so readers see the old file or the complete new one.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        # mkstemp creates 0600 files; give the result the mode a plain open() would have.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


@contextlib.contextmanager
def file_lock(path: str | os.PathLike):
    """Hold an exclusive advisory lock on ``path`` (created if missing) for the block.

    For work that several processes may start at once (two sweeps, or test workers, asking
    for the same data cache or source checkpoint): the first builds it, the others wait and
    then find it. ``flock`` locks are released by the OS when the holder dies, so a killed
    process never leaves a stale lock.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as handle:
        fcntl.flock(handle.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(handle.fileno(), fcntl.LOCK_UN)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Atomically write UTF-8 text (see ``atomic_write_bytes``)."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Atomically write ``obj`` as indented, key-sorted JSON."""
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")


def as_json(obj: Any) -> Any:
    """``obj`` as JSON gives it back (tuples become lists, NumPy scalars numbers): what a
    record or metadata read from a file compares equal to."""
    return json.loads(json.dumps(obj, default=_json_default))


def append_line(path: str | os.PathLike, line: str) -> None:
    """Append one complete line to a log-structured file (e.g. JSONL) and fsync it.

    A single ``write`` of a line shorter than the pipe buffer is not torn by other writers;
    a crash mid-write can leave at most a partial *last* line, which readers of JSONL files
    written here must skip (see ``experiments`` result readers).
    """
    if "\n" in line:
        raise ValueError("append_line takes a single line without newlines")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "ab") as f:
        f.write((line + "\n").encode("utf-8"))
        f.flush()
        os.fsync(f.fileno())


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of ``data``."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's contents, read in blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def config_hash(config: Any, *, length: int = 12) -> str:
    """Short stable hash of a JSON-serialisable config (dataclasses are converted to dicts)."""
    if dataclasses.is_dataclass(config) and not isinstance(config, type):
        config = dataclasses.asdict(config)
    text = json.dumps(config, sort_keys=True, default=_json_default)
    return sha256_bytes(text.encode("utf-8"))[:length]


_CHECKSUM_KEY = "__sha256__"


def save_arrays(path: str | os.PathLike, arrays: Mapping[str, np.ndarray], *, metadata: Mapping[str, Any] | None = None) -> Path:
    """Atomically save named arrays (+ JSON metadata) as an ``.npz`` with an embedded checksum.

    The checksum covers every array's bytes, dtype and shape and the metadata, so
    ``load_arrays`` detects truncation and bit rot. No pickling: object arrays are refused.
    """
    payload = {}
    for name, value in arrays.items():
        value = np.asarray(value)
        if value.dtype == object:
            raise TypeError(f"array {name!r} has dtype object; only numeric arrays are saved")
        payload[name] = value
    meta_text = json.dumps(dict(metadata or {}), sort_keys=True, default=_json_default)
    payload["__metadata__"] = np.frombuffer(meta_text.encode("utf-8"), dtype=np.uint8)
    payload[_CHECKSUM_KEY] = np.frombuffer(_digest(payload).encode("ascii"), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, **payload)
    return atomic_write_bytes(path, buffer.getvalue())


def load_arrays(path: str | os.PathLike) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Load an archive written by ``save_arrays``; returns ``(arrays, metadata)``.

    Raises:
      FileNotFoundError: no file at ``path``.
      CorruptFileError: the file is truncated, not an archive, or fails its checksum.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no such file: {path}")
    try:
        with np.load(path, allow_pickle=False) as archive:
            payload = {name: archive[name] for name in archive.files}
    except (zipfile.BadZipFile, ValueError, OSError, EOFError) as error:
        raise CorruptFileError(f"{path} is not a readable array archive ({error})") from error
    if _CHECKSUM_KEY not in payload or "__metadata__" not in payload:
        raise CorruptFileError(f"{path} has no checksum/metadata: not written by pcal_jax.io.save_arrays")
    stored = payload.pop(_CHECKSUM_KEY).tobytes().decode("ascii")
    if stored != _digest(payload):
        raise CorruptFileError(f"{path} fails its checksum (truncated or modified)")
    metadata = json.loads(payload.pop("__metadata__").tobytes().decode("utf-8"))
    return payload, metadata


def _digest(payload: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for name in sorted(k for k in payload if k != _CHECKSUM_KEY):
        value = np.ascontiguousarray(payload[name])
        h.update(name.encode("utf-8"))
        h.update(str(value.dtype).encode("ascii"))
        h.update(str(value.shape).encode("ascii"))
        h.update(value.tobytes())
    return h.hexdigest()
