"""The error every reader in `mapping` raises for bad input files."""


class DataError(ValueError):
    """A data file is missing, malformed or inconsistent; the message names the file and the problem."""
