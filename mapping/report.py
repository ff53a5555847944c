"""A pipeline run's scores and report: metrics.json (strict JSON: no NaN or infinity, null instead), report.md
with its figures (mapping.report_figures: what the cleaning removed, the share marked moving, the meshes from
above) and report.html (mapping.report_html: interactive 3D view of the cleaned mesh and the removed points).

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
from mosmap_common import strict_json, write_text_atomic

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
    """Everything metrics.json holds for a finished `StaticMapPipeline`, strict JSON (a score without counts and
    the rate of a stage of no time are null)."""
    state, processed = pipeline.state, pipeline.state.processed
    stages = {name: {"seconds": s, "hz": processed / s if s > 0 else None} for name, s in state.seconds.items()}
    document = {
        "drive": pipeline.drive.name,
        "scans": processed,
        "resumed_from_scan": pipeline.resumed_from,
        "skipped": state.skipped,
        "timings": stages,
        "peak_memory_mb": peak_mb,
        "moving_object_segmentation": {row: state.scores[row].as_dict() for row in MOS_ROWS if row in state.scores},
        "static_map": {name: static_map_scores(counts) for name, counts in state.map_counts.items()},
        "moving_share": [{"scan": int(scan), "share": float(share)} for scan, share in state.moving_share],
    }
    reference = pipeline.drive.static_mesh
    if reference is not None and state.scores and meshes:
        truth = pipeline.truth
        document["meshes"] = mesh_scores(meshes, reference, truth["moving"].points(), truth["static"].points())
    return strict_json(document)


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def _f(value: float, digits: int = 1) -> str:
    return "-" if value is None or (isinstance(value, float) and math.isnan(value)) else f"{value:.{digits}f}"


def _cleaning_markdown(cleaning: dict, figure: str | None) -> list[str]:
    """report.md's section on what the cleaning removed from the raw mesh."""
    parts = ["", "## What the cleaning removed", ""]
    radius = f"{cleaning['radius_m']:.2f} m"
    if not cleaning["triangles"]:
        return parts + [f"No triangle of the raw mesh lies farther than {radius} from the cleaned (belief) mesh."]
    n = len(cleaning["crops"])
    crops = f"{n} square{'s' if n != 1 else ''} of {cleaning['crop_size_m']:.0f} m, lettered on the overview"
    parts.append(
        f"{cleaning['triangles']} triangles of the raw mesh ({cleaning['area_m2']:.1f} m²) lie farther than {radius}"
        f" from the cleaned (belief) mesh. Where they cover the most area ({crops}): the raw mesh with those"
        " triangles in red, beside the cleaned mesh."
    )
    rows = [
        [c["label"], f"{c['centre_m'][0]:.0f}, {c['centre_m'][1]:.0f}", _f(c["removed_area_m2"])]
        for c in cleaning["crops"]
    ]
    parts += ["", _table(["crop", "centre x, y (m)", "removed (m²)"], rows)]
    return parts + (["", f"![removed triangles]({figure})"] if figure else [])


def report_markdown(metrics: dict, figures: dict[str, str], cleaning: dict | None = None) -> str:
    """report.md's text; `figures`: relative paths of the figures drawn ("overview", "cleaned", "moving_share")."""
    parts = [f"# mosmap run: {metrics['drive']}", "", f"{metrics['scans']} scans, {len(metrics['skipped'])} skipped."]
    parts += ["", "Interactive 3D view of the cleaned mesh and the removed points: [report.html](report.html)."]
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
    if cleaning is not None:
        parts += _cleaning_markdown(cleaning, figures.get("cleaned"))
    if "moving_share" in figures:
        parts += ["", "## Share of each scan's points marked moving", "", f"![moving share]({figures['moving_share']})"]
    rows = [[name, _f(v["seconds"], 2), _f(v["hz"], 2)] for name, v in metrics["timings"].items()]
    parts += [
        "",
        "## Timings",
        "",
        _table(["stage", "seconds", "Hz"], rows),
        "",
        f"Peak memory: {metrics['peak_memory_mb']:.0f} MB.",
    ]
    if "overview" in figures:
        parts += [
            "",
            "## Meshes from above (red: on the raw mesh the triangles removed, on the belief's the points kept out;"
            " blue: the crops)",
            "",
            f"![meshes]({figures['overview']})",
        ]
    return "\n".join(parts) + "\n"


FIGURES = {
    "overview": "figures/meshes_top.png",
    "cleaned": "figures/cleaned_regions.png",
    "moving_share": "figures/moving_share.png",
}


def write_figures(out: Path, metrics: dict, meshes: dict, removed: np.ndarray) -> tuple[dict, dict | None]:
    """OUT/figures/*.png (drawn where there is something to draw; earlier ones not drawn now are removed);
    returns the figures' relative paths by name and the cleaning summary (None without raw and belief meshes)."""
    from mapping import report_figures as rf

    drawn, cleaning = {}, None
    raw, belief = meshes.get("raw"), meshes.get("belief")
    if raw is not None and belief is not None:
        cleaning = rf.cleaning_summary(raw, belief)
        if len(cleaning["boxes"]):
            rf.render_cleaned_crops(out / FIGURES["cleaned"], raw, belief, cleaning)
            drawn["cleaned"] = FIGURES["cleaned"]
    if meshes:  # no merged mesh (outputs.merge_meshes): no mesh figure
        boxes, red = (cleaning["boxes"], cleaning["mask"]) if cleaning else (np.zeros((0, 2, 2)), None)
        rf.render_overview(out / FIGURES["overview"], meshes, removed, boxes, red)
        drawn["overview"] = FIGURES["overview"]
    if metrics.get("moving_share"):
        share = metrics["moving_share"]
        rf.render_moving_share(out / FIGURES["moving_share"], [s["scan"] for s in share], [s["share"] for s in share])
        drawn["moving_share"] = FIGURES["moving_share"]
    for name, relative in FIGURES.items():
        if name not in drawn:
            (out / relative).unlink(missing_ok=True)
    return drawn, cleaning


def write_report(out: Path, metrics: dict, meshes: dict, removed: np.ndarray) -> None:
    """OUT/report.md, its figures (OUT/figures/*.png) and OUT/report.html; `meshes`: the merged meshes by name
    ("raw", "belief", "4dmos"), `removed`: (N,3) world points the mask kept out."""
    from mapping.report_html import write_report_html

    removed = np.asarray(removed, np.float64).reshape(-1, 3)
    figures, cleaning = write_figures(out, metrics, meshes, removed)
    public = None if cleaning is None else {k: v for k, v in cleaning.items() if k not in ("mask", "boxes")}
    write_report_html(out / "report.html", metrics, meshes.get("belief"), removed, public)
    write_text_atomic(out / "report.md", report_markdown(metrics, figures, public))
