"""OUT/report.html: a self-contained page (plotly.js inlined, opens offline) with an interactive 3D view of the
cleaned mesh (decimated) and the points the cleaning removed, and the share marked moving along the drive.

Coordinates are world metres (the drive's frame, z up), stored as float32.
"""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np
import trimesh

from mosmap_common import write_text_atomic

MAX_TRIANGLES = 200_000
MAX_POINTS = 100_000


def subsample_faces(vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0):
    """`count` of the (F,3) faces drawn uniformly (seeded) and the vertices they use: ((V',3), (count,3))."""
    chosen = faces[np.sort(np.random.default_rng(seed).choice(len(faces), count, replace=False))]
    used, inverse = np.unique(chosen, return_inverse=True)
    return vertices[used], inverse.reshape(-1, 3)


def decimate(vertices: np.ndarray, faces: np.ndarray, max_faces: int = MAX_TRIANGLES):
    """(V,3) m vertices, (F,3) faces reduced to at most `max_faces` triangles: ((V',3), (F',3)). Open3D's vertex
    clustering (linear time; quadric decimation takes ~10 s for 1M triangles), its cell grown until the mesh fits;
    a uniform face subsample if it never does."""
    vertices, faces = np.asarray(vertices, np.float64), np.asarray(faces, np.int64)
    if len(faces) <= max_faces:
        return vertices, faces
    import open3d as o3d

    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(faces))
    area = trimesh.triangles.area(vertices[faces]).sum()
    cell = max(np.sqrt(2.0 * area / max_faces), 1e-3)
    for _ in range(6):
        simple = mesh.simplify_vertex_clustering(cell)
        simple.remove_degenerate_triangles()
        simple.remove_unreferenced_vertices()
        count = len(simple.triangles)
        if 0 < count <= max_faces:
            return np.asarray(simple.vertices), np.asarray(simple.triangles, np.int64)
        cell *= 1.05 * np.sqrt(max(count, 1) / max_faces)
    return subsample_faces(vertices, faces, max_faces)


def subsample_points(points: np.ndarray, max_points: int = MAX_POINTS, seed: int = 0) -> np.ndarray:
    """At most `max_points` of the (N,3) points, drawn uniformly (seeded), in their order."""
    if len(points) <= max_points:
        return points
    return points[np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))]


def key_numbers(metrics: dict, cleaning: dict | None) -> list[str]:
    """Short 'name: value' strings for the page's title: scans, moving IoU, static-map AA, removed area."""
    numbers = [f"{metrics['scans']} scans"]
    mos = metrics.get("moving_object_segmentation", {})
    row = next((r for r in ("belief with delay", "belief without delay", "scan") if r in mos), None)
    if row and mos[row].get("iou") is not None:
        numbers.append(f"moving IoU ({row}) {mos[row]['iou']:.1f}%")
    belief = metrics.get("static_map", {}).get("belief", {})
    if belief.get("associated_accuracy") is not None:
        numbers.append(f"static-map AA {belief['associated_accuracy']:.2f}%")
    if cleaning is not None:
        numbers.append(f"{cleaning['triangles']} raw triangles removed ({cleaning['area_m2']:.0f} m²)")
    return numbers


def scene_figure(vertices: np.ndarray, faces: np.ndarray, points: np.ndarray, title: str, totals: tuple[int, int]):
    """A plotly Figure: the (V,3)/(F,3) mesh grey by height and the (N,3) removed points red, true aspect.
    `totals`: the full mesh's triangles and the full count of removed points, for the legend."""
    import plotly.graph_objects as go

    vertices, points = np.asarray(vertices, np.float32), np.asarray(points, np.float32).reshape(-1, 3)
    faces = np.asarray(faces, np.int32).reshape(-1, 3)
    mesh = go.Mesh3d(
        x=vertices[:, 0], y=vertices[:, 1], z=vertices[:, 2], i=faces[:, 0], j=faces[:, 1], k=faces[:, 2],
        intensity=vertices[:, 2], colorscale=[[0, "#505050"], [1, "#e0e0e0"]], showscale=False, flatshading=True,
        name=f"cleaned mesh ({len(faces)} of {totals[0]} triangles)", showlegend=True, hoverinfo="skip",
    )  # fmt: skip
    removed = go.Scatter3d(
        x=points[:, 0], y=points[:, 1], z=points[:, 2], mode="markers", marker={"size": 1.5, "color": "red"},
        name=f"removed points ({len(points)} of {totals[1]})", hoverinfo="skip",
    )  # fmt: skip
    figure = go.Figure([mesh, removed])
    figure.update_layout(
        title=title, height=800, template="plotly_white", margin={"l": 0, "r": 0, "t": 60, "b": 0},
        scene={"aspectmode": "data", "xaxis_title": "x (m)", "yaxis_title": "y (m)", "zaxis_title": "z (m)"},
        legend={"itemsizing": "constant"},
    )  # fmt: skip
    return figure


def share_figure(scans: np.ndarray, shares: np.ndarray):
    """A plotly Figure: the share (0-1) of each scan's points marked moving against the (S,) scan index, percent."""
    import plotly.graph_objects as go

    line = go.Scatter(x=np.asarray(scans, np.int32), y=100 * np.asarray(shares, np.float32), mode="lines")
    figure = go.Figure([line])
    figure.update_layout(
        title="Share of each scan's points marked moving", xaxis_title="scan", yaxis_title="marked moving (%)",
        height=320, template="plotly_white",
    )  # fmt: skip
    return figure


def report_html(
    metrics: dict,
    mesh: trimesh.Trimesh | None,
    removed: np.ndarray,
    cleaning: dict | None = None,
    max_faces: int = MAX_TRIANGLES,
    max_points: int = MAX_POINTS,
) -> str:
    """report.html's text: the cleaned `mesh` (None: no merged mesh) decimated, the (N,3) `removed` points
    subsampled, and the moving share (metrics' "moving_share"); plotly.js inlined once."""
    drive = html.escape(str(metrics["drive"]))
    numbers = key_numbers(metrics, cleaning)
    title = f"mosmap run: {drive}"
    parts, include = [], True
    if mesh is not None and len(mesh.faces):
        vertices, faces = decimate(mesh.vertices, mesh.faces, max_faces)
        points = subsample_points(np.asarray(removed, np.float64).reshape(-1, 3), max_points)
        figure = scene_figure(
            vertices, faces, points, f"{title}: {', '.join(numbers)}", (len(mesh.faces), len(removed))
        )
        parts.append(figure.to_html(include_plotlyjs=include, full_html=False, div_id="mosmap-scene"))
        include = False
    else:
        parts.append("<p>No merged cleaned mesh (outputs.merge_meshes, or too large to merge): no 3D view.</p>")
    share = metrics.get("moving_share", [])
    if share:
        scans, shares = [s["scan"] for s in share], [s["share"] for s in share]
        div = share_figure(np.array(scans), np.array(shares)).to_html(
            include_plotlyjs=include, full_html=False, div_id="mosmap-moving-share"
        )
        parts.append(div)
    head = f'<meta charset="utf-8"><title>{title}</title>'
    body = f"<h1>{title}</h1><p>{html.escape(', '.join(numbers))}.</p>" + "\n".join(parts)
    return f"<!DOCTYPE html>\n<html><head>{head}</head><body>{body}</body></html>\n"


def write_report_html(path: Path, metrics: dict, mesh, removed: np.ndarray, cleaning: dict | None = None, **limits):
    """Write `report_html`'s page to `path` atomically."""
    write_text_atomic(path, report_html(metrics, mesh, removed, cleaning, **limits))
