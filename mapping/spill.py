"""Tiles of a growing store that the sensor has left, kept on disk and read back when it comes near again.

A store (a TSDF volume's voxel blocks, a set of voxel points) is cut into squares of `side` metres in x and y.
`TileSpill` keeps in memory the tiles within `reach` metres of where the store is updated, and writes the
others, once the sensor is more than reach + side away (so a tile does not go back and forth on a boundary),
to compressed files in `folder` (one `IX_IY-N.npz` a tile, atomically). Before every update near a tile on disk
the tile is read back whole, so a drive that loops back fuses into exactly the volume that never left memory.
A file is never rewritten: each write takes a new N, and with `keep_recalled` the files of tiles read back stay
until `commit()`, so a checkpoint that lists the tiles on disk (mapping.checkpoint) stays whole until the next.
"""

from __future__ import annotations

import zipfile
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

import numpy as np

from mosmap_common import DataError, atomic_path

Tile = tuple[int, int]
# Disk tiles `TileSpill.everything` keeps read: three columns of neighbours of a long drive's tiles.
RECENT_TILES = 96


class SpillableStore(Protocol):
    """What a store offers `TileSpill`: its tiles in memory, and whole tiles out and back in."""

    def resident_tiles(self, side: float) -> np.ndarray:
        """(T, 2) int64 indices of the tiles holding data in memory."""

    def pop_tiles(self, side: float, tiles: set[Tile]) -> dict[Tile, dict[str, np.ndarray]]:
        """Remove these tiles' data from memory and return it, arrays by name, a tile each."""

    def put(self, arrays: dict[str, np.ndarray]) -> None:
        """Take back one tile's data as `pop_tiles` gave it (its voxels are not in memory)."""


def tile_codes(tiles: np.ndarray) -> np.ndarray:
    """(N, 2) int64 tile indices -> (N,) int64 codes, one a tile (for sorting and set tests in one dimension)."""
    return (tiles[:, 0] << 32) + (tiles[:, 1] & 0xFFFFFFFF)


def code_tiles(codes: np.ndarray) -> np.ndarray:
    """The inverse of `tile_codes`."""
    iy = codes & 0xFFFFFFFF
    return np.stack([(codes - iy) >> 32, np.where(iy >= 1 << 31, iy - (1 << 32), iy)], 1)


def group_by_tile(tiles: np.ndarray, wanted: set[Tile]) -> dict[Tile, np.ndarray]:
    """Rows of (N, 2) `tiles` that lie in each wanted tile (ascending), for the wanted tiles that have any."""
    wanted_codes = tile_codes(np.array(sorted(wanted), dtype=np.int64).reshape(-1, 2))
    codes = tile_codes(tiles)
    rows = np.flatnonzero(np.isin(codes, wanted_codes))
    if len(rows) == 0:
        return {}
    rows = rows[np.argsort(codes[rows], kind="stable")]
    unique, starts = np.unique(codes[rows], return_index=True)
    ends = np.append(starts[1:], len(rows))
    return {tuple(t): rows[a:b] for t, a, b in zip(code_tiles(unique).tolist(), starts, ends, strict=True)}


def unique_tiles(tiles: np.ndarray) -> np.ndarray:
    """(T, 2) distinct rows of (N, 2) tile indices."""
    return code_tiles(np.unique(tile_codes(tiles)))


def square_distance(tiles: np.ndarray, side: float, position: np.ndarray) -> np.ndarray:
    """(T,) distance in x, y from `position` (3,) metres to each tile's square (0 inside it)."""
    low = tiles * side
    gap = np.maximum(np.maximum(low - position[:2], 0.0), position[:2] - (low + side))
    return np.hypot(gap[:, 0], gap[:, 1])


class TileSpill:
    """The tiles of one store on disk under `folder`; `visit(position)` before updating the store from there,
    `leave(position)` to write out what is far; `everything()` every tile's data at the end, memory or disk."""

    def __init__(self, store: SpillableStore, folder: Path, side: float, reach: float, keep_recalled: bool = False):
        if not side > 0 or not reach > 0:
            raise ValueError(f"tile side and reach must be positive, got {side} and {reach}")
        self.store, self.folder, self.side, self.reach = store, Path(folder), float(side), float(reach)
        self.keep_recalled = keep_recalled
        self.on_disk: dict[Tile, str] = {}  # tile -> its file's name in `folder`
        self.stale: list[str] = []  # files of tiles read back, kept until `commit`
        self.written = self.recalled = 0  # tiles written out and read back so far
        self._looked: np.ndarray | None = None  # (x, y) where `leave` last looked

    def path(self, tile: Tile) -> Path:
        return self.folder / self.on_disk[tile]

    def commit(self) -> None:
        """Delete the files of the tiles read back since the last commit (a newer checkpoint lists none)."""
        for name in self.stale:
            (self.folder / name).unlink(missing_ok=True)
        self.stale.clear()

    def check_files(self, checkpoint: Path) -> None:
        """Before a resume: every tile file the checkpoint lists must exist (DataError naming it)."""
        for name in self.on_disk.values():
            if not (self.folder / name).is_file():
                raise DataError(f"{self.folder / name}: missing, and {checkpoint} needs it; rerun with --overwrite")

    def drop_unlisted(self) -> None:
        """On a resume: delete the tile files the checkpoint does not list (read back before it, written after it)."""
        self.stale.clear()
        listed = set(self.on_disk.values())
        if self.folder.is_dir():
            for path in self.folder.iterdir():
                if path.name not in listed:
                    path.unlink()

    def visit(self, position: np.ndarray) -> None:
        """Read back every tile on disk within reach of `position` (3,) metres."""
        if not self.on_disk:
            return
        tiles = np.array(sorted(self.on_disk), dtype=np.int64)
        for tile in tiles[square_distance(tiles, self.side, position) <= self.reach].tolist():
            self._recall(tuple(tile))

    def recall_all(self) -> None:
        """Read every tile on disk back into the store (the end of a drive, for stores written out whole)."""
        for tile in sorted(self.on_disk):
            self._recall(tile)

    def _recall(self, tile: Tile) -> None:
        self.store.put(self.read(tile))
        name = self.on_disk.pop(tile)
        if self.keep_recalled:
            self.stale.append(name)
        else:
            (self.folder / name).unlink()
        self.recalled += 1

    def leave(self, position: np.ndarray) -> int:
        """Write out the tiles in memory farther than reach + side from `position`; returns how many. Looks again
        only once the sensor moved half a tile from where it last looked (so tiles up to reach + 1.5 sides away
        can stay in memory)."""
        if self._looked is not None and np.hypot(*(position[:2] - self._looked)) < self.side / 2:
            return 0
        self._looked = np.array(position[:2], dtype=np.float64)
        tiles = self.store.resident_tiles(self.side)
        if len(tiles) == 0:
            return 0
        far = tiles[square_distance(tiles, self.side, position) > self.reach + self.side]
        if len(far) == 0:
            return 0
        self.folder.mkdir(parents=True, exist_ok=True)
        for tile in {tuple(t) for t in far.tolist()} & self.on_disk.keys():
            self._recall(tile)  # its file and the new cells leave together
        for tile, arrays in self.store.pop_tiles(self.side, {tuple(t) for t in far.tolist()}).items():
            name = f"{tile[0]}_{tile[1]}-{self.written}.npz"
            with atomic_path(self.folder / name) as tmp, open(tmp, "wb") as file:
                np.savez_compressed(file, **arrays)
            self.on_disk[tile] = name
            self.written += 1
        return len(far)

    def read(self, tile: Tile) -> dict[str, np.ndarray]:
        """A tile's arrays from its file; DataError naming the file when it is missing or unreadable."""
        path = self.path(tile)
        try:
            with np.load(path) as stored:
                return {name: stored[name] for name in stored.files}
        except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
            raise DataError(f"{path}: cannot read this tile of the run ({error})") from None

    def everything(self) -> tuple[list[Tile], Callable[[Tile], dict[str, np.ndarray] | None]]:
        """At the end of a drive: every tile (sorted) and a reader of a tile's data (None for a tile without
        any). The store's tiles move out of it; disk tiles are read on demand, the last few kept, so that
        neighbouring tiles can be read together while memory holds few of them."""
        in_memory = {tuple(t) for t in self.store.resident_tiles(self.side).tolist()}
        for tile in in_memory & self.on_disk.keys():
            self._recall(tile)  # a tile both places (cells reached past `reach`): one whole, or an error
        resident = self.store.pop_tiles(self.side, in_memory)
        recent: OrderedDict[Tile, dict[str, np.ndarray]] = OrderedDict()

        def read(tile: Tile) -> dict[str, np.ndarray] | None:
            if tile in resident:
                return resident[tile]
            if tile not in self.on_disk:
                return None
            if tile not in recent:
                recent[tile] = self.read(tile)
                if len(recent) > RECENT_TILES:
                    recent.popitem(last=False)
            recent.move_to_end(tile)
            return recent[tile]

        return sorted(resident.keys() | self.on_disk.keys()), read
