"""Drop numba's on-disk kernel cache when any kernel source changed.

numba keys a cached kernel on its own file's timestamp only, but ``vehicle._simulate``
compiles ``fc.fc_tick`` and ``world.step`` into itself: after an edit to ``fc.py`` a stale
``_simulate`` would run the old FC against the new parameter layout. So the cache is
stamped with a digest of every kernel source and emptied when it differs. It runs when
``sitl`` is imported, before any kernel loads.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

_HERE = Path(__file__).resolve().parent
_SOURCES = ("world.py", "fc.py", "vehicle.py")


def drop_stale_kernels(cache_dir: Path = _HERE / "__pycache__") -> bool:
    """Empty ``cache_dir`` of numba files if the sources changed since they were built;
    True if it did. A read-only or missing cache is left alone (numba then compiles in
    memory)."""
    digest = hashlib.sha256(b"".join((_HERE / name).read_bytes() for name in _SOURCES)).hexdigest()
    stamp = cache_dir / "numba-sources.sha256"
    try:
        if stamp.read_text() == digest:
            return False
    except OSError:
        pass
    try:
        for f in list(cache_dir.glob("*.nbi")) + list(cache_dir.glob("*.nbc")):
            f.unlink(missing_ok=True)
        cache_dir.mkdir(exist_ok=True)
        stamp.write_text(digest)
    except OSError:
        return False
    return True
