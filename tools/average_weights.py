"""Average mosmap checkpoints into one (weight averaging of snapshots, or of a fine-tune and its start).

    python -m tools.average_weights OUT.pt CHECKPOINT[:SHARE] CHECKPOINT[:SHARE] ...

Shares default to 1 and are normalised. `mos.checkpoint.average_checkpoints` says what is averaged.
"""

import argparse
from pathlib import Path

from mos.checkpoint import average_checkpoints
from mosmap_common import DataError


def part(text: str) -> tuple[Path, float]:
    """CHECKPOINT or CHECKPOINT:SHARE -> (path, share); an existing file's name may hold colons."""
    path, colon, share = text.rpartition(":")
    if not colon or Path(text).is_file():
        return Path(text), 1.0
    try:
        return Path(path), float(share)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text}: the share after ':' must be a number") from None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("out", type=Path, help="the checkpoint to write (not one of the inputs)")
    parser.add_argument(
        "parts",
        type=part,
        nargs="+",
        metavar="CHECKPOINT[:SHARE]",
        help="a mosmap checkpoint and its share (default 1)",
    )
    args = parser.parse_args()
    try:
        print(f"wrote {average_checkpoints(args.parts, args.out)}")
    except (DataError, ValueError) as exc:
        raise SystemExit(f"error: {exc}") from None


if __name__ == "__main__":
    main()
