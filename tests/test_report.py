"""The report: strict-JSON metrics, what the cleaning removed (triangles, crops, figures) and report.html, on a
synthetic street (a ground plane and two parked "cars" in the raw mesh, the ground alone in the cleaned one)."""

import base64
import json
import re
from math import nan
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from PIL import Image

from mapping.report import metrics_document, report_markdown, write_report
from mapping.report_figures import cleaned_faces, cleaning_summary, pick_crops, top_view
from mapping.report_html import decimate, report_html

SPACING = 0.25  # m, the synthetic meshes' triangle size (a TSDF mesh's is a voxel, 0.1 m)
CARS = {"A": ((-15.0, -2.0), (4.0, 2.0, 1.5)), "B": ((15.0, 2.0), (1.5, 1.0, 1.0))}  # xy centre, size (m)


def ground_plane(length: float = 50.0, width: float = 12.0) -> trimesh.Trimesh:
    """A grid of triangles at z = 0 (a road along x), centred on the origin, metres."""
    n, m = int(length / SPACING) + 1, int(width / SPACING) + 1
    x, y = np.meshgrid(np.linspace(-length / 2, length / 2, n), np.linspace(-width / 2, width / 2, m), indexing="ij")
    vertices = np.column_stack([x.ravel(), y.ravel(), np.zeros(n * m)])
    corner = (np.arange(n - 1)[:, None] * m + np.arange(m - 1)[None, :]).ravel()
    faces = np.concatenate(
        [np.column_stack([corner, corner + m, corner + 1]), np.column_stack([corner + 1, corner + m, corner + m + 1])]
    )
    return trimesh.Trimesh(vertices, faces, process=False)  # fmt: skip


def car(centre, size) -> trimesh.Trimesh:
    """A box standing on the ground (z from 0) with triangles no longer than SPACING."""
    box = trimesh.creation.box(extents=size)
    box.apply_translation([centre[0], centre[1], size[2] / 2])
    vertices, faces = trimesh.remesh.subdivide_to_size(box.vertices, box.faces, max_edge=SPACING)
    return trimesh.Trimesh(vertices, faces, process=False)


@pytest.fixture(scope="module")
def street():
    """raw = ground + cars A and B, cleaned = ground; the (F_raw,) car label of each raw triangle ('' on the ground)."""
    ground, cars = ground_plane(), {name: car(*spec) for name, spec in CARS.items()}
    raw = trimesh.util.concatenate([ground, *cars.values()])
    labels = np.concatenate([np.full(len(ground.faces), "")] + [np.full(len(m.faces), n) for n, m in cars.items()])
    return raw, ground_plane(), labels


def test_the_removed_triangles_are_the_cars(street):
    raw, cleaned, labels = street
    removed = cleaned_faces(raw, cleaned)
    assert removed.shape == (len(raw.faces),)
    assert not removed[labels == ""].any()  # the ground is in the cleaned mesh
    above = raw.triangles_center[:, 2] > 0.25  # what of a car stands above the cleaning's 0.2 m
    assert removed[(labels != "") & above].all()
    assert not removed[(labels != "") & (raw.triangles_center[:, 2] < 0.1)].any()  # a car's floor lies on the ground
    assert cleaned_faces(raw, trimesh.Trimesh()).all() and len(cleaned_faces(trimesh.Trimesh(), cleaned)) == 0


def test_crops_cover_the_cars_most_removed_area_first(street):
    raw, cleaned, labels = street
    removed = cleaned_faces(raw, cleaned)
    boxes, areas = pick_crops(raw.triangles_center[removed, :2], raw.area_faces[removed], size=10.0, count=4)
    assert len(boxes) == 2 and areas[0] > areas[1] > 0  # car A is the larger
    for box, name in zip(boxes, "AB", strict=True):
        bounds = raw.triangles_center[labels == name]
        assert (bounds[:, :2].min(0) >= box[0]).all() and (bounds[:, :2].max(0) <= box[1]).all()
        np.testing.assert_allclose(box[1] - box[0], 10.0)
    assert pick_crops(np.zeros((0, 2)), np.zeros(0))[0].shape == (0, 2, 2)


def test_crops_never_overlap():
    """Removed area spread along a 200 m road: the squares over it are disjoint, most area first."""
    rng = np.random.default_rng(0)
    centres = np.column_stack([rng.uniform(0, 200, 5000), rng.uniform(-3, 3, 5000)])
    boxes, areas = pick_crops(centres, rng.uniform(0, 1, 5000), size=25.0, count=4)
    assert len(boxes) == 4 and (np.diff(areas) <= 1e-9).all()
    for i in range(4):
        for j in range(i):
            assert (np.abs(boxes[i].mean(0) - boxes[j].mean(0)) >= 25.0 - 1e-9).any()


def test_top_view_covers_every_pixel_and_shows_the_highest_triangle():
    """A ground grid of triangles 5 pixels wide leaves no pixel empty; a roof above it hides it, in chunks too."""
    ground, box = ground_plane(10.0, 10.0), np.array([[-4.0, -4.0], [4.0, 4.0]])
    roof = np.array([[-1.0, -1.0, 2.0], [1.0, -1.0, 2.0], [1.0, 1.0, 2.0], [-1.0, 1.0, 2.0]])
    vertices = np.concatenate([ground.vertices, roof])
    v = len(ground.vertices)
    faces = np.concatenate([ground.faces, [[v, v + 1, v + 2], [v, v + 2, v + 3]]])
    for chunk in (1 << 19, 1000):
        image = top_view(vertices, faces, box, SPACING / 5, chunk)
        assert image.shape == (160, 160) and (image >= 0).all()
        assert (image[60:100, 60:100] >= len(ground.faces)).all()  # the roof, 2 m square about the centre
        assert (image[:30] < len(ground.faces)).all() and (image[:30] >= 0).all()
    assert (top_view(vertices, faces[:0], box, 0.1) == -1).all()


def fake_pipeline(shares=((0, 0.05), (1, 0.25), (2, 0.10))):
    """What metrics_document reads of a StaticMapPipeline, with a stage of no time and scores of nothing (NaN, as
    mos.metrics.IoUCounts gives: importing it would import torch)."""
    state = SimpleNamespace(
        processed=len(shares),
        seconds={"read": 0.0, "total": 1.5},
        skipped=[],
        scores={
            "belief with delay": SimpleNamespace(as_dict=lambda: dict.fromkeys(("iou", "precision", "recall"), nan))
        },
        map_counts={"belief": {"static": 0, "static_kept": 0, "moving": 0, "moving_removed": 0}},
        moving_share=list(shares),
    )
    return SimpleNamespace(state=state, drive=SimpleNamespace(name="street_7", static_mesh=None), resumed_from=None)


def test_metrics_document_is_strict_json():
    metrics = metrics_document(fake_pipeline(), {}, 812.0)
    text = json.dumps(metrics, allow_nan=False)  # raises on NaN or infinity
    assert metrics["timings"]["read"]["hz"] is None and metrics["timings"]["total"]["hz"] == pytest.approx(2.0)
    assert metrics["static_map"]["belief"]["static_accuracy"] is None
    assert metrics["moving_object_segmentation"]["belief with delay"]["iou"] is None
    shares = [(s["scan"], s["share"]) for s in json.loads(text)["moving_share"]]
    assert shares == [(0, 0.05), (1, 0.25), (2, 0.1)]
    assert "| read | 0.00 | - |" in report_markdown(metrics, {})


def plotly_traces(page: str) -> list[dict]:
    """Every trace of every Plotly.newPlot call in the page, typed arrays ({dtype, bdata}) decoded to numpy."""

    def decode(value):
        if isinstance(value, dict) and set(value) >= {"dtype", "bdata"}:
            return np.frombuffer(base64.b64decode(value["bdata"]), np.dtype(value["dtype"]))
        return value

    traces, decoder = [], json.JSONDecoder()
    for call in re.finditer(r'Plotly\.newPlot\(\s*"[^"]+",\s*', page):
        data, _ = decoder.raw_decode(page, call.end())
        traces += [{key: decode(value) for key, value in trace.items()} for trace in data]
    return traces


def test_report_html_is_self_contained_and_holds_the_decimated_mesh_and_removed_points(street):
    raw, cleaned, labels = street
    metrics = metrics_document(fake_pipeline(), {}, 812.0)
    removed = raw.triangles_center[labels != ""]
    page = report_html(metrics, cleaned, removed, max_faces=5000, max_points=300)
    assert not re.search(r"<script[^>]*\bsrc=", page)  # plotly.js inlined, nothing loaded from elsewhere
    assert page.count("<script") >= 2 and len(page) > 1_000_000  # plotly.min.js is some 4 MB
    assert "street_7" in page
    vertices, faces = decimate(cleaned.vertices, cleaned.faces, 5000)
    assert 0 < len(faces) <= 5000 < len(cleaned.faces)
    traces = {trace["type"]: trace for trace in plotly_traces(page)}
    mesh, points, share = traces["mesh3d"], traces["scatter3d"], traces["scatter"]
    assert len(mesh["x"]) == len(vertices) and len(mesh["i"]) == len(faces)
    np.testing.assert_allclose(np.column_stack([mesh["x"], mesh["y"], mesh["z"]]), vertices, atol=1e-4)
    assert len(points["x"]) == 300 and np.isin(points["x"], removed[:, 0].astype(np.float32)).all()
    assert list(share["x"]) == [0, 1, 2]
    no_mesh = report_html(metrics, None, np.zeros((0, 3)))
    assert "no 3D view" in no_mesh and [t["type"] for t in plotly_traces(no_mesh)] == ["scatter"]


def _image_is_drawn(path) -> bool:
    """A PNG of more than a few distinct colours (not blank)."""
    image = np.asarray(Image.open(path).convert("RGB")).astype(np.int32)
    colours = np.unique((image[..., 0] << 16) | (image[..., 1] << 8) | image[..., 2])
    return path.stat().st_size > 10_000 and len(colours) > 20


def test_write_report_draws_the_crops_the_share_and_the_page(street, tmp_path):
    raw, cleaned, labels = street
    metrics = metrics_document(fake_pipeline(), {}, 812.0)
    removed = raw.triangles_center[labels != ""]
    write_report(tmp_path, metrics, {"raw": raw, "belief": cleaned}, removed)
    figures = tmp_path / "figures"
    assert sorted(p.name for p in figures.iterdir()) == ["cleaned_regions.png", "meshes_top.png", "moving_share.png"]
    assert all(_image_is_drawn(p) for p in figures.iterdir())
    crops = np.asarray(Image.open(figures / "cleaned_regions.png").convert("RGB")).astype(int)
    assert ((crops[..., 0] > 180) & (crops[..., 1] < 60) & (crops[..., 2] < 60)).sum() > 500  # the red triangles
    text = (tmp_path / "report.md").read_text()
    for name in ("cleaned_regions.png", "moving_share.png", "meshes_top.png", "report.html"):
        assert name in text
    assert "| A |" in text and "| B |" in text
    assert (tmp_path / "report.html").stat().st_size > 1_000_000
    assert not [p for p in tmp_path.rglob("*") if ".tmp-" in p.name]

    write_report(tmp_path, metrics, {}, np.zeros((0, 3)))  # meshes not merged: the share plot alone
    assert sorted(p.name for p in figures.iterdir()) == ["moving_share.png"]  # the earlier run's are gone
    assert "What the cleaning removed" not in (tmp_path / "report.md").read_text()
    assert "no 3D view" in (tmp_path / "report.html").read_text()


def test_nothing_removed_is_said_and_gets_no_crop(street):
    cleaned = street[1]
    summary = cleaning_summary(cleaned, cleaned)
    assert summary["triangles"] == 0 and summary["crops"] == [] and summary["boxes"].shape == (0, 2, 2)
    public = {k: v for k, v in summary.items() if k not in ("mask", "boxes")}
    text = report_markdown(metrics_document(fake_pipeline(), {}, 1.0), {}, public)
    assert "No triangle of the raw mesh lies farther than 0.20 m" in text and "cleaned_regions" not in text


def test_write_report_with_empty_meshes(tmp_path):
    metrics = metrics_document(fake_pipeline(shares=()), {}, 1.0)
    empty = trimesh.Trimesh()
    write_report(tmp_path, metrics, {"raw": empty, "belief": empty}, np.zeros((0, 3)))
    assert (tmp_path / "report.md").exists() and (tmp_path / "report.html").exists()
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == ["meshes_top.png"]
