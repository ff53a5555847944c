"""What the cleaning removed, for the report: the raw-mesh triangles with no cleaned surface nearby, the squares
of the drive where they cover the most area, and the report's figures (PNG, written atomically).

All coordinates are world metres (the drive's frame, z up); figures look from above (x right, y up).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mosmap_common import atomic_path

CLEANED_RADIUS_M = 0.2  # two TSDF voxels: a raw triangle farther than this from the cleaned mesh was removed
CROP_SIZE_M = 25.0
CROPS = 4
CROP_MIN_SHARE = 0.1  # a crop with less than this share of the first crop's removed area is not shown
CROP_LETTERS = "ABCDEFGH"
CROP_PIXELS = 500  # a crop's side in image pixels (0.05 m for 25 m: half a TSDF voxel)
OVERVIEW_PIXELS = 1200
MESH_TITLES = {"raw": "raw (all points)", "4dmos": "4DMOS-style", "belief": "belief (MapMOS)"}


def cleaned_faces(raw: trimesh.Trimesh, cleaned: trimesh.Trimesh, radius: float = CLEANED_RADIUS_M) -> np.ndarray:
    """(F_raw,) bool: raw triangles whose centre lies farther than `radius` metres from every cleaned-mesh vertex
    (TSDF meshes: vertices lie within a voxel of each other, so this is the distance to the surface, +-half a voxel)."""
    if len(raw.faces) == 0:
        return np.zeros(0, bool)
    if len(cleaned.vertices) == 0:
        return np.ones(len(raw.faces), bool)
    tree = cKDTree(np.asarray(cleaned.vertices, np.float64))
    distance = tree.query(raw.triangles_center, distance_upper_bound=radius, workers=-1)[0]
    return ~np.isfinite(distance)


def pick_crops(
    centres: np.ndarray, areas: np.ndarray, size: float = CROP_SIZE_M, count: int = CROPS
) -> tuple[np.ndarray, np.ndarray]:
    """Up to `count` non-overlapping squares of side `size` (m) over the most removed area: ((C,2,2) boxes as
    [[x_min, y_min], [x_max, y_max]], (C,) removed area m² in each), most first, from removed triangles'
    (N,2) xy centres and (N,) areas: the squares of a grid over the most area, each moved onto the area-weighted
    centre of its cell, skipped where it would overlap one already chosen; crops under CROP_MIN_SHARE of the first
    crop's area are left out (noise, not what the cleaning did)."""
    keep = areas > 0
    centres, areas = np.asarray(centres, np.float64)[keep], np.asarray(areas, np.float64)[keep]
    if len(areas) == 0:
        return np.zeros((0, 2, 2)), np.zeros(0)
    cells, which = np.unique(np.floor(centres / size).astype(np.int64), axis=0, return_inverse=True)
    which = which.ravel()
    cell_area = np.bincount(which, weights=areas, minlength=len(cells))
    cell_centre = np.stack([np.bincount(which, weights=areas * centres[:, d], minlength=len(cells)) for d in (0, 1)])
    cell_centre = (cell_centre / cell_area).T
    chosen: list[np.ndarray] = []
    for cell in np.argsort(-cell_area, kind="stable"):
        centre = cell_centre[cell]
        if all(np.abs(centre - other).max() >= size for other in chosen):
            chosen.append(centre)
        if len(chosen) == count:
            break
    chosen = np.array(chosen)
    boxes = np.stack([chosen - size / 2, chosen + size / 2], axis=1)
    inside = np.array([box_area(centres, areas, box) for box in boxes])
    order = np.argsort(-inside, kind="stable")
    order = order[inside[order] >= CROP_MIN_SHARE * inside[order[0]]]
    return boxes[order], inside[order]


def box_area(centres: np.ndarray, areas: np.ndarray, box: np.ndarray) -> float:
    """Sum of `areas` (N,) whose (N,2) xy `centres` lie in `box` [[x_min, y_min], [x_max, y_max]]."""
    return float(areas[in_box(centres, box)].sum())


def in_box(centres: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(N,) bool: the (N,2+) points whose xy lie in `box` [[x_min, y_min], [x_max, y_max]]."""
    xy = centres[:, :2]
    return ((xy >= box[0]) & (xy <= box[1])).all(axis=1)


def cleaning_summary(raw: trimesh.Trimesh, cleaned: trimesh.Trimesh) -> dict:
    """The removed triangles (mask), their count and area (m²), and the crops over the most removed area."""
    removed = cleaned_faces(raw, cleaned)
    areas = raw.area_faces[removed] if removed.any() else np.zeros(0)
    centres = raw.triangles_center[removed] if removed.any() else np.zeros((0, 3))
    boxes, crop_areas = pick_crops(centres[:, :2], areas)
    crops = [
        {"label": CROP_LETTERS[i], "centre_m": box.mean(0).tolist(), "removed_area_m2": float(area)}
        for i, (box, area) in enumerate(zip(boxes, crop_areas, strict=True))
    ]
    summary = {"triangles": int(removed.sum()), "area_m2": float(areas.sum()), "radius_m": CLEANED_RADIUS_M}
    summary["crop_size_m"] = CROP_SIZE_M
    return {**summary, "crops": crops, "mask": removed, "boxes": boxes}


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(figure, path: Path, dpi: int = 110) -> None:
    plt = _pyplot()
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=dpi)
    plt.close(figure)


def subcentroids(level: int) -> np.ndarray:
    """(level², 3) barycentric weights: the centres of a triangle's sub-triangles when each edge is cut in `level`."""
    i, j = np.meshgrid(np.arange(level), np.arange(level), indexing="ij")
    up = np.column_stack([i.ravel(), j.ravel()])[(i + j).ravel() <= level - 1] + 1 / 3
    down = np.column_stack([i.ravel(), j.ravel()])[(i + j).ravel() <= level - 2] + 2 / 3
    ij = np.concatenate([up, down]) / level
    return np.column_stack([ij, 1 - ij.sum(1)])


def face_samples(triangles: np.ndarray, pixel: float, max_level: int = 128) -> tuple[np.ndarray, np.ndarray]:
    """Points (S,3) over the (F,3,3) triangles, closer than `pixel` (m) in xy, and the (S,) face of each: level² a
    triangle, level = its longest xy edge in pixels, at most `max_level` (TSDF triangles: 1 to 3)."""
    xy = triangles[:, :, :2]
    edge = np.linalg.norm(xy - np.roll(xy, 1, axis=1), axis=2).max(1)
    level = np.clip(np.ceil(edge / pixel), 1, max_level).astype(np.int64)
    points, faces = [], []
    for n in np.unique(level):
        chosen = np.flatnonzero(level == n)
        points.append(np.matmul(subcentroids(int(n)), triangles[chosen]).reshape(-1, 3))
        faces.append(np.repeat(chosen, n * n))
    return np.concatenate(points or [np.zeros((0, 3))]), np.concatenate(faces or [np.zeros(0, np.int64)])


def top_view(
    vertices: np.ndarray, faces: np.ndarray, box: np.ndarray, pixel: float, chunk: int = 1 << 19
) -> np.ndarray:
    """(H,W) image over `box` [[x_min, y_min], [x_max, y_max]] (m), row 0 at y_max, `pixel` m a pixel: the index
    into the (F,3) `faces` of the (V,3) `vertices` of the highest triangle over each pixel, -1 where none is. The
    faces are sampled `chunk` at a time (memory)."""
    width, height = np.maximum(np.ceil((box[1] - box[0]) / pixel).astype(int), 1)
    image, highest = np.full(height * width, -1, np.int64), np.full(height * width, -np.inf)
    for start in range(0, len(faces), chunk):
        points, which = face_samples(vertices[faces[start : start + chunk]], pixel)
        col = np.floor((points[:, 0] - box[0, 0]) / pixel).astype(np.int64)
        row = np.floor((box[1, 1] - points[:, 1]) / pixel).astype(np.int64)
        inside = (col >= 0) & (col < width) & (row >= 0) & (row < height)
        flat, z, which = (row * width + col)[inside], points[inside, 2], which[inside] + start
        here = np.full(height * width, -np.inf)
        np.maximum.at(here, flat, z)
        top = z >= here[flat]  # the chunk's highest sample of its pixel (of equal heights, any)
        best = np.full(height * width, -1, np.int64)
        best[flat[top]] = which[top]
        higher = here > highest
        image[higher], highest[higher] = best[higher], here[higher]
    return image.reshape(height, width)


def face_colours(z: np.ndarray, z_range: tuple[float, float], red: np.ndarray | None = None) -> np.ndarray:
    """(F+1,4) RGBA: grey by the (F,) heights over `z_range` (m), red where `red` (F,) bool, and last white (no
    surface, image value -1)."""
    plt = _pyplot()
    low, high = z_range
    colours = plt.cm.gray(0.15 + 0.7 * np.clip((z - low) / max(high - low, 1e-6), 0, 1)).reshape(-1, 4)
    if red is not None:
        colours[red] = (0.85, 0.05, 0.05, 1.0)
    return np.concatenate([colours, [(1.0, 1.0, 1.0, 1.0)]])


def surface(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A mesh's (V,3) vertices, (F,3) faces and (F,3) triangle centres (m), read once (trimesh hashes on each read)."""
    if len(mesh.faces) == 0:
        return np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros((0, 3))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), np.asarray(mesh.triangles_center)


def draw_top(ax, mesh: tuple, box: np.ndarray, pixel: float, z_range, red=None, red_points=None) -> None:
    """A `surface` from above over `box`, grey by height over `z_range` (m), the faces flagged in `red` (F,) bool
    and the pixels holding any of the (N,2+) `red_points`, red."""
    vertices, faces, centres = mesh
    chosen = np.flatnonzero(in_box(centres, box + np.array([[-1.0], [1.0]])))  # those just outside cover the border
    image = top_view(vertices, faces[chosen], box, pixel)
    rgba = face_colours(centres[chosen, 2], z_range, None if red is None else red[chosen])[image]
    if red_points is not None and len(red_points):
        col = np.floor((red_points[:, 0] - box[0, 0]) / pixel).astype(np.int64)
        row = np.floor((box[1, 1] - red_points[:, 1]) / pixel).astype(np.int64)
        inside = (col >= 0) & (col < image.shape[1]) & (row >= 0) & (row < image.shape[0])
        rgba[row[inside], col[inside]] = (0.85, 0.05, 0.05, 1.0)
    ax.imshow(rgba, extent=(box[0, 0], box[1, 0], box[0, 1], box[1, 1]), interpolation="antialiased")
    ax.set(xlim=(box[0, 0], box[1, 0]), ylim=(box[0, 1], box[1, 1]), aspect="equal")


def render_cleaned_crops(path: Path, raw: trimesh.Trimesh, cleaned: trimesh.Trimesh, summary: dict) -> None:
    """One row a crop: the raw mesh with the removed triangles red, beside the cleaned mesh; from above."""
    plt = _pyplot()
    boxes, mask, raw, cleaned = summary["boxes"], summary["mask"], surface(raw), surface(cleaned)
    figure, axes = plt.subplots(len(boxes), 2, figsize=(10, 5 * len(boxes)), squeeze=False)
    for row, (box, crop) in enumerate(zip(boxes, summary["crops"], strict=True)):
        inside = in_box(raw[2], box)
        z = raw[2][inside & ~mask, 2] if (inside & ~mask).any() else raw[2][inside, 2]
        z_range = tuple(np.percentile(z, [2, 98])) if len(z) else (0.0, 1.0)
        pixel = float((box[1] - box[0]).max()) / CROP_PIXELS
        draw_top(axes[row, 0], raw, box, pixel, z_range, mask)
        draw_top(axes[row, 1], cleaned, box, pixel, z_range)
        label = f"{crop['label']}: {crop['removed_area_m2']:.1f} m² removed"
        axes[row, 0].set_title(f"{label}, raw mesh (removed triangles red)")
        axes[row, 1].set_title(f"{crop['label']}: cleaned mesh (belief)")
        axes[row, 0].set_ylabel("y (m)")
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    _save(figure, path)


def render_moving_share(path: Path, scans: np.ndarray, shares: np.ndarray) -> None:
    """The share (0-1) of each scan's points the mask kept out, against the (S,) scan index, in percent."""
    plt = _pyplot()
    figure, ax = plt.subplots(figsize=(10, 3))
    ax.plot(scans, 100 * np.asarray(shares), lw=0.8, color="tab:red")
    if len(shares):
        ax.axhline(100 * float(np.mean(shares)), color="grey", lw=0.8, ls="--", label="mean")
        ax.legend(loc="upper right")
    ax.set(xlabel="scan", ylabel="points marked moving (%)", ylim=(0, None))
    ax.xaxis.get_major_locator().set_params(integer=True)
    ax.grid(alpha=0.3)
    _save(figure, path)


def render_overview(path: Path, meshes: dict, removed: np.ndarray, boxes: np.ndarray, red=None) -> None:
    """Top-down view of each mesh side by side (grey by height); on the raw one the faces flagged in `red` (F,) bool,
    on the belief's the (N,3) points its mask kept out, red; the crops' squares, lettered."""
    plt = _pyplot()
    names = [n for n in ("raw", "4dmos", "belief") if n in meshes]
    bounds = np.concatenate([meshes[n].vertices for n in names if len(meshes[n].vertices)] or [np.zeros((1, 3))])
    low, high = np.percentile(bounds[:, :2], 1, axis=0) - 5, np.percentile(bounds[:, :2], 99, axis=0) + 5
    aspect = (high[1] - low[1]) / (high[0] - low[0])
    if aspect < 0.5:  # a long drive along x: one panel above the other
        grid, size = (len(names), 1), (14, len(names) * (max(14 * aspect, 2.0) + 0.8))
    else:
        grid, size = (1, len(names)), (6 * len(names), 6 * min(aspect, 2.0))
    figure, axes = plt.subplots(*grid, figsize=size, squeeze=False)
    view, pixel = np.array([low, high]), float((high - low).max()) / OVERVIEW_PIXELS
    z_range = tuple(np.percentile(bounds[:, 2], [2, 98]))
    for ax, name in zip(axes.ravel(), names, strict=True):
        red_faces, red_points = (red if name == "raw" else None), (removed if name == "belief" else None)
        draw_top(ax, surface(meshes[name]), view, pixel, z_range, red_faces, red_points)
        for letter, box in zip(CROP_LETTERS, boxes, strict=False):
            (x0, y0), (x1, y1) = box
            ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="tab:blue", lw=1)
            ax.annotate(letter, (x1, y1), color="tab:blue", fontsize=12, fontweight="bold")
        ax.set(title=MESH_TITLES.get(name, name), xlabel="x (m)", ylabel="y (m)")
    _save(figure, path)
