"""A pipeline run's scores and report: metrics.json, report.md and its top-down figure.

Moving-object rows follow the paper's Table III (scan only, belief without and with delay, 4DMOS-style)
as moving IoU / precision / recall over every labelled point of every scan, the points `mosmap eval`
counts (`mapping.evaluation.add_scan`; points the odometry cropped are predicted static). Static-map
rows follow the DynamicMap benchmark: static accuracy = share of static points kept in the map, dynamic
accuracy = share of moving points removed, and their geometric mean. With the simulator's ground-truth
static mesh, each mesh gets accuracy, completeness (of the reference surface the drive observed) and
ghost area.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from mapping.io.mesh_io import load_mesh
from mapping.mesh_metrics import accuracy, completeness, ghost_area
from mosmap_common import atomic_path, write_text_atomic

MOS_ROWS = ("scan", "belief without delay", "belief with delay", "4DMOS-style")  # the paper's Table III
MESH_NAMES = {"raw": "raw (all points)", "4dmos": "4DMOS-style", "belief": "belief (MapMOS)"}
OBSERVED_RADIUS_M = 0.3


def _percent(num: int, den: int) -> float:
    return 100.0 * num / den if den else math.nan


def static_map_scores(counts: dict[str, int]) -> dict[str, float]:
    """Static accuracy, dynamic accuracy and their geometric mean, percent."""
    sa = _percent(counts["static_kept"], counts["static"])
    da = _percent(counts["moving_removed"], counts["moving"])
    return {"static_accuracy": sa, "dynamic_accuracy": da, "associated_accuracy": math.sqrt(sa * da), **counts}


def observed_reference(reference: trimesh.Trimesh, static_points: np.ndarray) -> trimesh.Trimesh:
    """The reference triangles within OBSERVED_RADIUS_M of a static point the drive saw."""
    distance = cKDTree(static_points).query(reference.triangles_center, distance_upper_bound=OBSERVED_RADIUS_M)[0]
    return reference.submesh([np.flatnonzero(np.isfinite(distance))], append=True)


def mesh_scores(meshes: dict, reference_path: Path, moving: np.ndarray, static: np.ndarray) -> dict:
    """Accuracy, completeness and ghost area of each mesh against the drive's ground-truth static mesh."""
    reference = observed_reference(load_mesh(reference_path), static)
    scores = {}
    for name, mesh in meshes.items():
        if len(mesh.faces) == 0:
            scores[name] = {"triangles": 0}
            continue
        scores[name] = {
            "triangles": len(mesh.faces),
            "accuracy_m": accuracy(mesh, reference)["mean_m"],
            "completeness": 100.0 * completeness(mesh, reference),
            "ghost_area_m2": ghost_area(mesh, moving, static),
        }
    return scores


def metrics_document(pipeline, meshes: dict, peak_mb: float) -> dict:
    """Everything metrics.json holds for a finished `StaticMapPipeline`."""
    state, processed = pipeline.state, pipeline.state.processed
    stages = {name: {"seconds": s, "hz": processed / s if s > 0 else math.inf} for name, s in state.seconds.items()}
    document = {
        "drive": pipeline.drive.name,
        "scans": processed,
        "skipped": state.skipped,
        "timings": stages,
        "peak_memory_mb": peak_mb,
        "moving_object_segmentation": {row: state.scores[row].as_dict() for row in MOS_ROWS if row in state.scores},
        "static_map": {name: static_map_scores(counts) for name, counts in state.map_counts.items()},
    }
    reference = pipeline.drive.static_mesh
    if reference is not None and state.scores and meshes:
        truth = pipeline.truth
        document["meshes"] = mesh_scores(meshes, reference, truth["moving"].points(), truth["static"].points())
    return document


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def _f(value: float, digits: int = 1) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def report_markdown(metrics: dict, figure: str | None) -> str:
    """report.md's text."""
    parts = [f"# mosmap run: {metrics['drive']}", "", f"{metrics['scans']} scans, {len(metrics['skipped'])} skipped."]
    if metrics["skipped"]:
        parts += ["", _table(["scan", "error"], [[s["scan"], s["error"]] for s in metrics["skipped"]])]
    mos = metrics["moving_object_segmentation"]
    if mos:
        rows = [[row, _f(v["iou"]), _f(v["precision"]), _f(v["recall"])] for row, v in mos.items()]
        parts += [
            "",
            "## Moving object segmentation (moving class, %)",
            "",
            _table(["", "IoU", "precision", "recall"], rows),
        ]
    static = metrics["static_map"]
    if static and any(v["static"] for v in static.values()):
        rows = [
            [
                MESH_NAMES.get(n, n),
                _f(v["static_accuracy"], 2),
                _f(v["dynamic_accuracy"], 2),
                _f(v["associated_accuracy"], 2),
            ]
            for n, v in static.items()
        ]
        parts += ["", "## Static map (points, %)", "", _table(["map", "static acc.", "dynamic acc.", "AA"], rows)]
    if "meshes" in metrics:
        rows = [
            [
                MESH_NAMES.get(n, n),
                str(v["triangles"]),
                _f(v.get("accuracy_m"), 3),
                _f(v.get("completeness")),
                _f(v.get("ghost_area_m2"), 2),
            ]
            for n, v in metrics["meshes"].items()
        ]
        header = ["mesh", "triangles", "accuracy (m)", "completeness (%)", "ghost area (m²)"]
        parts += ["", "## Meshes against the ground-truth static mesh", "", _table(header, rows)]
    rows = [[name, _f(v["seconds"], 2), _f(v["hz"], 2)] for name, v in metrics["timings"].items()]
    parts += [
        "",
        "## Timings",
        "",
        _table(["stage", "seconds", "Hz"], rows),
        "",
        f"Peak memory: {metrics['peak_memory_mb']:.0f} MB.",
    ]
    if figure:
        parts += [
            "",
            "## Meshes from above (on the belief mesh, the points kept out in red)",
            "",
            f"![meshes]({figure})",
        ]
    return "\n".join(parts) + "\n"


def render_meshes(path: Path, meshes: dict, removed: np.ndarray) -> None:
    """Top-down view of each mesh side by side (grey by height); on the belief's, the points its mask kept out, red."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [n for n in ("raw", "4dmos", "belief") if n in meshes]
    figure, axes = plt.subplots(1, len(names), figsize=(6 * len(names), 6), squeeze=False)
    bounds = np.concatenate([meshes[n].vertices for n in names if len(meshes[n].vertices)] or [np.zeros((1, 3))])
    low, high = np.percentile(bounds[:, :2], 1, axis=0) - 5, np.percentile(bounds[:, :2], 99, axis=0) + 5
    for ax, name in zip(axes[0], names, strict=True):
        centres = meshes[name].triangles_center if len(meshes[name].faces) else np.zeros((0, 3))
        ax.scatter(centres[:, 0], centres[:, 1], c=centres[:, 2], cmap="gray", s=0.05, linewidths=0, rasterized=True)
        if name == "belief" and len(removed):
            ax.scatter(removed[:, 0], removed[:, 1], c="red", s=0.3, linewidths=0, rasterized=True)
        ax.set(title=MESH_NAMES[name], xlim=(low[0], high[0]), ylim=(low[1], high[1]), aspect="equal")
        ax.set_xlabel("x (m)")
    axes[0][0].set_ylabel("y (m)")
    figure.tight_layout()
    with atomic_path(path) as tmp:
        figure.savefig(tmp, dpi=110)
    plt.close(figure)


def write_report(out: Path, metrics: dict, meshes: dict, removed: np.ndarray) -> None:
    """OUT/report.md and OUT/figures/meshes_top.png."""
    figure = "figures/meshes_top.png" if meshes else None  # no merged mesh (outputs.merge_meshes): no figure
    if figure:
        render_meshes(out / figure, meshes, removed)
    write_text_atomic(out / "report.md", report_markdown(metrics, figure))
