"""The error every reader in `mapping` raises for bad input files."""

import os
from pathlib import Path


class DataError(ValueError):
    """A data file is missing, malformed or inconsistent; the message names the file and the problem."""


def existing_file(path: str | os.PathLike, what: str) -> Path:
    """`path` as a Path, or a DataError naming it when there is no such file (`what`: 'scan', 'label', ...)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: {what} file not found")
    return path
