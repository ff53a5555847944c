"""The DynamicMap benchmark's format (KTH-RPL/DynamicMap_Benchmark): a sequence folder with pcd/NNNNNN.pcd.

Each PCD holds one scan's points already in the world frame; its VIEWPOINT line is the sensor pose in that frame,
`tx ty tz qw qx qy qz` (world <- sensor). The benchmark writes binary float32 `x y z intensity` files (its
scripts/py/utils/pcdpy3.py `save_pcd`); this reader takes ASCII and binary PCD with any float or integer fields.

`DynamicMapDrive(folder)` is a drive as `mapping.datasets` describes it: `read(i)` moves scan i's world points
into its sensor frame (what the network sees), `poses` are the VIEWPOINT poses, and `prefers_given_poses`
asks `mosmap run` to use them rather than KISS-ICP (`--odometry` registers the scans with KISS-ICP instead).

A method's result for the benchmark is one PCD of the cleaned map's points in the sequence's world frame
(`DIR/<method>_output.pcd`, the benchmark's `export_eval_pcd DIR <method>_output.pcd 0.05` labels every
ground-truth point by its distance to them): `pcd_header(n)` followed by the points as (n,3) little-endian float32
rows; `mosmap run` writes every run's static points so, OUT/mosmap_output.pcd.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mosmap_common import DataError, atomic_path

IDENTITY_VIEWPOINT = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
HEADER_LIMIT = 64 * 1024  # bytes of a PCD read while looking for its DATA line
PCD_TYPES = {("F", 4): "f4", ("F", 8): "f8", ("U", 1): "u1", ("U", 2): "u2", ("U", 4): "u4", ("U", 8): "u8"}
PCD_TYPES.update({("I", 1): "i1", ("I", 2): "i2", ("I", 4): "i4", ("I", 8): "i8"})


@dataclass(frozen=True)
class PcdHeader:
    """A PCD file's header: fields with their numpy kinds and counts, the point count, the viewpoint (7,) or None
    where the file has no VIEWPOINT line, the DATA kind and the byte offset where the data starts."""

    fields: list[str]
    kinds: list[str]
    counts: list[int]
    points: int
    viewpoint: tuple[float, ...] | None
    data: str
    offset: int

    def dtype(self) -> np.dtype:
        """The little-endian record of one point (PCD's binary data is the writing machine's order, in practice LE)."""
        return np.dtype([(f"{name}_{i}", "<" + kind, (count,)) for i, (name, kind, count) in enumerate(self.columns)])

    @property
    def columns(self) -> list[tuple[str, str, int]]:
        return list(zip(self.fields, self.kinds, self.counts, strict=True))

    def column(self, name: str) -> int:
        """Index of field `name`'s first value in a point's values (ASCII columns)."""
        at = 0
        for field, _, count in self.columns:
            if field == name:
                return at
            at += count
        raise KeyError(name)


def read_pcd_header(path: str | os.PathLike) -> PcdHeader:
    """The header of the PCD at `path`; DataError naming the file when it is not one."""
    path = Path(path)
    try:
        with open(path, "rb") as file:
            head = file.read(HEADER_LIMIT)
    except OSError as error:
        raise DataError(f"{path}: cannot read ({error.strerror or error})") from None
    entries, offset = {}, 0
    while True:
        end = head.find(b"\n", offset)
        if end < 0:
            raise DataError(f"{path}: not a PCD file (no DATA line in its header)")
        line = head[offset:end].decode("ascii", "replace").strip()
        offset = end + 1
        if not line or line.startswith("#"):
            continue
        key, _, value = line.partition(" ")
        entries[key.upper()] = value.split()
        if key.upper() == "DATA":
            break
    try:
        fields = entries["FIELDS"]
        sizes = [int(v) for v in entries["SIZE"]]
        types = [v.upper() for v in entries["TYPE"]]
        counts = [int(v) for v in entries.get("COUNT", ["1"] * len(fields))]
        width, height = int(entries["WIDTH"][0]), int(entries.get("HEIGHT", ["1"])[0])
        points = int(entries.get("POINTS", [width * height])[0])
        viewpoint = tuple(float(v) for v in entries["VIEWPOINT"]) if "VIEWPOINT" in entries else None
    except (KeyError, ValueError, IndexError) as error:
        raise DataError(f"{path}: not a valid PCD header ({type(error).__name__}: {error})") from None
    if not len(fields) == len(sizes) == len(types) == len(counts):
        raise DataError(f"{path}: PCD header's FIELDS, SIZE, TYPE and COUNT differ in length")
    unknown = [f"{t}{s}" for t, s in zip(types, sizes, strict=True) if (t, s) not in PCD_TYPES]
    if unknown:
        raise DataError(f"{path}: PCD field types {', '.join(unknown)} unknown")
    if viewpoint is not None and len(viewpoint) != 7:
        raise DataError(f"{path}: VIEWPOINT has {len(viewpoint)} values, not 7 (tx ty tz qw qx qy qz)")
    kinds = [PCD_TYPES[key] for key in zip(types, sizes, strict=True)]
    return PcdHeader(fields, kinds, counts, points, viewpoint, entries["DATA"][0].lower(), offset)


def read_pcd(path: str | os.PathLike, header: PcdHeader | None = None) -> np.ndarray:
    """(N,3) float64 x y z of every point of an ASCII or binary PCD, in file order (NaN rows kept)."""
    path = Path(path)
    header = header or read_pcd_header(path)
    missing = [name for name in "xyz" if name not in header.fields]
    if missing:
        raise DataError(f"{path}: PCD without field {', '.join(missing)} (fields: {' '.join(header.fields)})")
    data = path.read_bytes()[header.offset :]
    if header.data == "binary":
        dtype = header.dtype()
        need = header.points * dtype.itemsize
        if len(data) < need:
            raise DataError(
                f"{path}: {len(data)} data bytes, its header's {header.points} points of {dtype.itemsize} need "
                f"{need}; the file is truncated"
            )
        records = np.frombuffer(data, dtype, count=header.points)
        names = {field: name for field, name in zip(header.fields, dtype.names, strict=True)}
        return np.column_stack([records[names[axis]][:, 0] for axis in "xyz"]).astype(np.float64)
    if header.data == "ascii":
        width = sum(header.counts)
        try:
            values = np.array(data.split(), dtype=np.float64)
        except ValueError as error:
            raise DataError(f"{path}: ASCII PCD data that is not numbers ({error})") from None
        if len(values) != header.points * width:
            raise DataError(
                f"{path}: {len(values)} ASCII values, its header's {header.points} points of {width} need "
                f"{header.points * width}; the file is truncated"
            )
        values = values.reshape(header.points, width)
        return values[:, [header.column(axis) for axis in "xyz"]].copy()
    raise DataError(
        f"{path}: PCD DATA {header.data} is not supported; convert it to binary (e.g. pcl_convert_pcd_ascii_binary "
        f"{path.name} OUT.pcd 1)"
    )


def viewpoint_pose(viewpoint) -> np.ndarray:
    """(4,4) world <- sensor of a PCD VIEWPOINT tx ty tz qw qx qy qz (the quaternion normalised)."""
    from scipy.spatial.transform import Rotation

    tx, ty, tz, w, x, y, z = (float(v) for v in viewpoint)
    norm = np.sqrt(w * w + x * x + y * y + z * z)
    if not np.isfinite(norm) or norm < 1e-9:
        raise ValueError(f"VIEWPOINT quaternion {w} {x} {y} {z} is not a rotation")
    pose = np.eye(4)
    pose[:3, :3] = Rotation.from_quat([x, y, z, w]).as_matrix()
    pose[:3, 3] = tx, ty, tz
    return pose


def pose_viewpoint(pose: np.ndarray) -> tuple[float, ...]:
    """The VIEWPOINT tx ty tz qw qx qy qz of a (4,4) world <- sensor pose (qw >= 0)."""
    from scipy.spatial.transform import Rotation

    pose = np.asarray(pose, np.float64)
    x, y, z, w = Rotation.from_matrix(pose[:3, :3]).as_quat()
    sign = 1.0 if w >= 0 else -1.0
    return (*(float(v) for v in pose[:3, 3]), *(sign * float(v) for v in (w, x, y, z)))


def pcd_header(
    n_points: int, viewpoint=IDENTITY_VIEWPOINT, columns=(("x", "f4"), ("y", "f4"), ("z", "f4")), data="binary"
) -> bytes:
    """The header of a PCD of `n_points` rows of float `columns` ((name, numpy kind) pairs) stored as `data`, with
    the VIEWPOINT tx ty tz qw qx qy qz (None: no VIEWPOINT line). The defaults are the benchmark's output layout
    (its pcdpy3.save_pcd for (N,3) data; PCL's loadPCDFile<PointXYZI> reads it, intensity left 0): n_points rows
    of 3 little-endian float32, x y z, 12 bytes a point, nothing after."""
    lines = [
        "# .PCD v0.7 - Point Cloud Data file format",
        "VERSION 0.7",
        "FIELDS " + " ".join(name for name, _ in columns),
        "SIZE " + " ".join(kind[1] for _, kind in columns),
        "TYPE " + " ".join("F" for _ in columns),
        "COUNT " + " ".join("1" for _ in columns),
        f"WIDTH {n_points}",
        "HEIGHT 1",
        *([] if viewpoint is None else ["VIEWPOINT " + " ".join(repr(float(v)) for v in viewpoint)]),
        f"POINTS {n_points}",
        f"DATA {data}",
    ]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_pcd(
    path: str | os.PathLike,
    points: np.ndarray,
    viewpoint=IDENTITY_VIEWPOINT,
    data: str = "binary",
    dtype: str = "f4",
    intensity: np.ndarray | None = None,
) -> None:
    """Write a PCD of (N,3) points (and (N,) `intensity`, float32) as `data` (binary or ascii) with x y z of
    `dtype` (f4 or f8), and the VIEWPOINT tx ty tz qw qx qy qz (None: no VIEWPOINT line), atomically."""
    points = np.asarray(points, np.float64)
    columns = [("x", dtype), ("y", dtype), ("z", dtype)] + ([("intensity", "f4")] if intensity is not None else [])
    records = np.zeros(len(points), [(name, "<" + kind) for name, kind in columns])
    for i, axis in enumerate("xyz"):
        records[axis] = points[:, i]
    if intensity is not None:
        records["intensity"] = intensity
    with atomic_path(path) as tmp, open(tmp, "wb") as file:
        file.write(pcd_header(len(points), viewpoint, columns, data))
        if data == "binary":
            file.write(records.tobytes())
        else:
            rows = [" ".join(repr(float(v)) for v in row) for row in records.tolist()]
            file.write(("\n".join(rows) + "\n").encode("ascii"))


def is_dynamicmap_folder(path: str | os.PathLike) -> bool:
    """Whether `path` is a DynamicMap sequence folder: DIR/pcd holding .pcd files."""
    pcd = Path(path) / "pcd"
    return pcd.is_dir() and any(pcd.glob("*.pcd"))


def _scan_order(path: Path) -> tuple:
    """Scans sort by number where they are named by it (000010 after 000009, 10 after 9), else by name."""
    return (0, int(path.stem), path.stem) if path.stem.isdigit() else (1, 0, path.stem)


class DynamicMapDrive:
    """A DynamicMap sequence folder (module docstring) as a drive; every scan's header is read when it opens."""

    has_labels = False
    static_mesh = None
    prefers_given_poses = True  # `mosmap run` uses the VIEWPOINT poses unless --odometry

    def __init__(self, path: str | os.PathLike):
        self.folder = Path(path)
        self.name = self.folder.name
        self.files = sorted((self.folder / "pcd").glob("*.pcd"), key=_scan_order)
        if not self.files:
            raise DataError(f"{self.folder / 'pcd'}: no .pcd scans")
        self.headers = [read_pcd_header(file) for file in self.files]
        poses = []
        for file, header in zip(self.files, self.headers, strict=True):
            if header.viewpoint is None:
                raise DataError(
                    f"{file}: no VIEWPOINT line, the sensor pose of a DynamicMap scan (tx ty tz qw qx qy qz); "
                    "add it to each scan, or for scans in the sensor frame run a folder of them with "
                    "--dataloader generic"
                )
            try:
                poses.append(viewpoint_pose(header.viewpoint))
            except ValueError as error:
                raise DataError(f"{file}: {error}") from None
        self.poses = np.stack(poses)

    def __len__(self) -> int:
        return len(self.files)

    def scan_name(self, index: int) -> str:
        return self.files[index].stem

    def read(self, index: int) -> tuple[np.ndarray, None]:
        """Scan `index`'s points in its sensor frame, (N,3) float64, file order; no per-point times."""
        world = read_pcd(self.files[index], self.headers[index])
        inverse = np.linalg.inv(self.poses[index])
        return world @ inverse[:3, :3].T + inverse[:3, 3], None

    def labels(self, index: int) -> None:
        return None

    def scan_time(self, index: int) -> None:
        return None
