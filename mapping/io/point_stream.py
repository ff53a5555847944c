"""Point files too large for memory: rows appended to a body file beside the target, finished with a header.

The body (`.NAME.body` in the target's folder) grows chunk by chunk; `finish(header)` writes the header (which
needs the final count) and the body into the target atomically and removes the body. A run that resumes from a
checkpoint `rewind()`s the body to the rows the checkpoint counted (mapping.checkpoint pickles the stream).
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from mosmap_common import DataError, atomic_path


class PointStream:
    """(N, 3) points appended as rows of 3 `dtype` values (little-endian) to the body of the file at `path`."""

    def __init__(self, path: str | os.PathLike, dtype: str = "<f4"):
        self.path, self.dtype, self.count = Path(path), np.dtype(dtype), 0

    @property
    def body(self) -> Path:
        return self.path.with_name(f".{self.path.name}.body")

    def append(self, points: np.ndarray) -> None:
        points = np.asarray(points)
        if points.ndim != 2 or points.shape[1] != 3:
            raise ValueError(f"points must have shape (N, 3), got {points.shape}")
        self.body.parent.mkdir(parents=True, exist_ok=True)
        with open(self.body, "ab") as file:
            file.write(np.ascontiguousarray(points, dtype=self.dtype).tobytes())
        self.count += len(points)

    def rewind(self) -> None:
        """Cut the body back to `count` rows (what a checkpoint counted); DataError naming it when it is shorter."""
        size = self.count * 3 * self.dtype.itemsize
        have = self.body.stat().st_size if self.body.is_file() else 0
        if have < size:
            raise DataError(f"{self.body}: holds {have} bytes, the checkpoint counted {size}; rerun with --overwrite")
        if self.body.is_file():
            os.truncate(self.body, size)

    def finish(self, header: bytes) -> None:
        """Write `header` and the rows into `path` atomically, then remove the body."""
        with atomic_path(self.path) as tmp, open(tmp, "wb") as file:
            file.write(header)
            if self.body.is_file():
                with open(self.body, "rb") as body:
                    shutil.copyfileobj(body, file, 1 << 24)
        self.body.unlink(missing_ok=True)
