"""FAISS-backed database of place descriptors with exclusion windows and safe persistence.

``DescriptorDatabase`` (contract: ``mptf_ros.database.DescriptorDatabase``) composes one part
per module:

* ``store.py``: the metadata columns (keyframe ids, stamps, poses, yaw signatures) and the
  exclusion windows;
* ``indexes.py``: the FAISS index holding the descriptors (flat, IVF that trains itself, HNSW);
* ``exact.py``: exact search in stages that prove their answer or decline, then the plain scan;
* ``fileformat.py``: the versioned, checksummed file and its atomic write;
* ``lock.py``: one writer per map (an advisory lock beside the file).
"""

from mptf_ros.database.descriptor_database import DescriptorDatabase, Match, open_database, sensor_note
from mptf_ros.database.fileformat import FORMAT_VERSION, DatabaseError, read_header, remove_stale_saves, sha256_file
from mptf_ros.database.indexes import INDEX_TYPES
from mptf_ros.database.lock import MapLock, MapLockError

__all__ = [
    "DescriptorDatabase",
    "DatabaseError",
    "Match",
    "FORMAT_VERSION",
    "INDEX_TYPES",
    "read_header",
    "sha256_file",
    "open_database",
    "MapLock",
    "MapLockError",
    "remove_stale_saves",
    "sensor_note",
]
