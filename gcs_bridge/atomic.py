"""A file replaced whole: written beside it, then renamed over it (``os.replace``), so a
reader polling it (the simulator, ``relay-gcs no-fly``) sees the old file or the new one,
never half of either."""

from __future__ import annotations

import os
from pathlib import Path


def write_atomic(path: str | Path, data: bytes | str) -> None:
    """Replace ``path`` with ``data``; OSError when it cannot (the old file stays)."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    try:
        if isinstance(data, str):
            tmp.write_text(data)
        else:
            tmp.write_bytes(data)
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
