"""The descriptor database file: layout, checks and the atomic write.

One file::

    b"MPTFDB\\r\\n"  | uint64 LE header length | sha256(header) (32 bytes) | JSON header | payload

The JSON header (keys sorted) names the format version, the model sha256, the descriptor
(key ``descriptor``), sensor, dim, index type and the payload arrays (name, dtype, shape,
offset); the payload is the raw arrays back to back, the FAISS index in FAISS's own
serialisation, and its sha256 is in the header. No pickle.

A save writes a temporary file in the same folder, fsyncs it and renames it over the target,
so a crash leaves either the old or the new file; it refuses to replace a file that is not a
valid database of the same model, descriptor and dim. Reading never writes. A path that is not
a regular file (a FIFO would hang a read) is refused; a save through a symbolic link replaces
the link's target.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import stat
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np

from mptf_ros.database.indexes import faiss_module

__all__ = [
    "FORMAT_VERSION",
    "DatabaseError",
    "FileIdentity",
    "check_file",
    "decode_arrays",
    "prepare_target",
    "read_header",
    "remove_stale_saves",
    "sha256_file",
    "write_atomic",
]

#: Version of the file layout written by ``save``; ``load`` refuses newer versions. 2: the
#: header names the map (``map_id``) and the keyframe clouds saved with it (``clouds``).
FORMAT_VERSION = 2
FORMAT_NAME = "mptf_ros.DescriptorDatabase"

_MAGIC = b"MPTFDB\r\n"
_PREFIX = struct.Struct("<8sQ32s")  # magic, header length, sha256 of the header
_MAX_HEADER = 16 * 1024 * 1024
_TMP_RE = r"^\.{name}\.tmp-(\d+)-[0-9a-f]+$"


class DatabaseError(ValueError):
    """A database file that cannot be used: missing, corrupt, other version, model or shape."""


def sha256_file(path: str | os.PathLike[str], chunk: int = 1 << 20) -> str:
    """Hex sha256 of a file, read in chunks (the model hash stored with the descriptors)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# --------------------------------------------------------------------------------- reading
def read_header(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON header of a database file (checked against its own checksum), without loading it."""
    return _read_header(Path(path))[0]


def _read_header(path: Path) -> tuple[dict[str, Any], int, int]:
    """Header dict, payload offset and payload size; DatabaseError on any inconsistency."""
    try:
        st = path.stat()
        require_regular(path, st)
        size = st.st_size
        with open(path, "rb") as f:
            prefix = f.read(_PREFIX.size)
            if not _MAGIC.startswith(prefix[: len(_MAGIC)]):
                raise DatabaseError(f"{path} is not an mptf_ros descriptor database (bad magic bytes)")
            if len(prefix) < _PREFIX.size:
                raise DatabaseError(f"{path} is truncated ({size} bytes): not a complete database file")
            magic, head_len, head_sha = _PREFIX.unpack(prefix)
            if magic != _MAGIC:
                raise DatabaseError(f"{path} is not an mptf_ros descriptor database (bad magic bytes)")
            if head_len > _MAX_HEADER or _PREFIX.size + head_len > size:
                raise DatabaseError(f"{path} is truncated or corrupt: header length {head_len}, file size {size}")
            head = f.read(head_len)
    except FileNotFoundError as err:
        raise DatabaseError(f"database file {path} does not exist") from err
    except IsADirectoryError as err:
        raise DatabaseError(f"database path {path} is a directory") from err
    except OSError as err:
        raise DatabaseError(f"cannot read database file {path}: {err}") from err
    if hashlib.sha256(head).digest() != head_sha:
        raise DatabaseError(f"{path} is corrupt: header checksum mismatch")
    try:
        header = json.loads(head)
    except ValueError as err:
        raise DatabaseError(f"{path} is corrupt: header is not JSON") from err
    if not isinstance(header, dict) or header.get("format") != FORMAT_NAME:
        raise DatabaseError(f"{path} is not an mptf_ros descriptor database")
    version = header.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION or version < 1:
        raise DatabaseError(f"{path} has format version {version!r}; this mptf_ros reads versions 1..{FORMAT_VERSION}")
    offset = _PREFIX.size + head_len
    payload_size = header.get("payload_nbytes")
    if not isinstance(payload_size, int) or offset + payload_size != size:
        raise DatabaseError(
            f"{path} is truncated or corrupt: expected {offset + (payload_size or 0)} bytes, found {size}"
        )
    return header, offset, payload_size


def _check_match(
    path: Path,
    header: dict[str, Any],
    model_sha256: str | None,
    descriptor: str | None,
    dim: int | None,
) -> None:
    if model_sha256 is not None and header.get("model_sha256") != model_sha256:
        raise DatabaseError(
            f"{path} was made by another model (sha256 {str(header.get('model_sha256'))[:12] or 'none'}..., "
            f"this model {model_sha256[:12] or 'none'}...): its descriptors are not comparable"
        )
    if descriptor is not None and header.get("descriptor") != descriptor:
        raise DatabaseError(f"{path} holds {header.get('descriptor')!r} descriptors, expected {descriptor!r}")
    if dim is not None and header.get("dim") != dim:
        raise DatabaseError(f"{path} holds {header.get('dim')}-d descriptors, expected {dim}-d")


def check_file(
    path: Path,
    expected_model_sha256: str | None,
    expected_descriptor: str | None,
    expected_dim: int | None,
    verify_payload: bool,
) -> tuple[dict[str, Any], bytes]:
    """Read and check a file; returns its header and (when verified) its payload bytes."""
    header, offset, size = _read_header(path)
    _check_match(path, header, expected_model_sha256, expected_descriptor, expected_dim)
    if not verify_payload:
        return header, b""
    with open(path, "rb") as f:
        f.seek(offset)
        payload = f.read(size)
    if len(payload) != size or hashlib.sha256(payload).hexdigest() != header["payload_sha256"]:
        raise DatabaseError(f"{path} is corrupt: payload checksum mismatch")
    return header, payload


def decode_arrays(header: dict[str, Any], payload: bytes) -> dict[str, np.ndarray]:
    """The payload's arrays by name, as read-only views of ``payload`` (ValueError when the
    header describes an object array)."""
    arrays = {}
    for spec in header["arrays"]:
        dtype = np.dtype(spec["dtype"])
        if dtype.hasobject:
            raise ValueError(f"array {spec['name']} has an object dtype")
        a = np.frombuffer(payload, dtype=dtype, count=int(np.prod(spec["shape"])), offset=spec["offset"])
        arrays[spec["name"]] = a.reshape(spec["shape"])
    return arrays


# --------------------------------------------------------------------------------- writing
class FileIdentity:
    """The file a database last wrote or read (path, inode, size, mtime): a save may replace
    that file without checking it again."""

    def __init__(self) -> None:
        self._stat: tuple[str, int, int, int] | None = None

    def remember(self, path: Path) -> None:
        st = path.stat()
        self._stat = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)

    def is_same(self, path: Path) -> bool:
        if self._stat is None:
            return False
        st = path.stat()
        return self._stat == (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns)


def prepare_target(
    path: Path, overwrite: bool, own: FileIdentity, model_sha256: str, descriptor: str, dim: int
) -> Path:
    """The file a save to ``path`` writes (a symbolic link followed), its folder created and
    stale temporary files of earlier saves removed; DatabaseError when an existing file there
    is not a regular file, or not a valid database of the same model, descriptor and dim (unless
    ``overwrite``, or it is the file ``own`` remembers)."""
    path = _resolve_target(path)
    if path.exists():
        require_regular(path, path.stat())
    if path.exists() and not overwrite and not own.is_same(path):
        try:
            check_file(path, model_sha256, descriptor, dim, verify_payload=True)
        except DatabaseError as err:
            raise DatabaseError(f"refusing to overwrite {path}: {err}") from err
    _folder(path).mkdir(parents=True, exist_ok=True)
    remove_stale_saves(path)
    return path


def write_atomic(path: Path, fields: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
    """Write header ``fields`` and ``arrays`` (in order) to ``path``: temporary file, fsync,
    rename, fsync of the folder."""
    folder = _folder(path)
    specs, offset = [], 0
    payload_hash = hashlib.sha256()
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        arrays[name] = a
        specs.append({"name": name, "dtype": a.dtype.str, "shape": list(a.shape), "offset": offset, "nbytes": a.nbytes})
        offset += a.nbytes
        payload_hash.update(memoryview(a).cast("B") if a.nbytes else b"")
    header = {
        "format": FORMAT_NAME,
        "format_version": FORMAT_VERSION,
        **fields,
        "faiss_version": faiss_module().__version__,
        "saved_unix_s": time.time(),
    }
    header.update({"arrays": specs, "payload_nbytes": offset, "payload_sha256": payload_hash.hexdigest()})
    head = json.dumps(header, sort_keys=True).encode()
    tmp = folder / f".{path.name}.tmp-{os.getpid()}-{os.urandom(4).hex()}"
    try:
        with open(tmp, "xb") as f:
            f.write(_PREFIX.pack(_MAGIC, len(head), hashlib.sha256(head).digest()))
            f.write(head)
            for a in arrays.values():
                if a.nbytes:
                    f.write(memoryview(a).cast("B"))
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(folder)


# --------------------------------------------------------------------------------- paths
def _folder(path: Path) -> Path:
    return path.parent if str(path.parent) else Path(".")


def _resolve_target(path: Path) -> Path:
    """``path`` with symbolic links followed: a save through a link replaces its target (the
    link stays a link), and a dangling link names the file to create."""
    return Path(os.path.realpath(path)) if path.is_symlink() else path


def require_regular(path: Path, st: os.stat_result) -> None:
    """Refuse a database path that is not a regular file (a FIFO would hang a read)."""
    if stat.S_ISREG(st.st_mode):
        return
    kind = ("a directory" if stat.S_ISDIR(st.st_mode) else "a FIFO" if stat.S_ISFIFO(st.st_mode)
            else "a socket" if stat.S_ISSOCK(st.st_mode) else "a device" if stat.S_ISCHR(st.st_mode) or stat.S_ISBLK(st.st_mode)
            else "not a regular file")
    raise DatabaseError(f"database path {path} is {kind}, not a regular file")


def remove_stale_saves(path: Path) -> None:
    """Delete temp files of earlier saves to ``path`` whose process no longer runs."""
    pattern = re.compile(_TMP_RE.format(name=re.escape(path.name)))
    for entry in _folder(path).iterdir():
        m = pattern.match(entry.name)
        if not m:
            continue
        pid = int(m.group(1))
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            entry.unlink(missing_ok=True)
        except PermissionError:
            pass


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)
