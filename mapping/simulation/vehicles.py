"""Parametric vehicle bodies: cars, vans, trucks and buses of real-world sizes, drawn fresh for every vehicle.

`sample_vehicle(rng, kind)` draws one `VehicleBody` (dimensions in metres, proportions, paint) from the
size distribution of its kind; `vehicle_mesh(body)` builds it in its own frame (origin on the ground under
the footprint centre, x forward, z up). Moving and parked vehicles come from the same family, so shape
never tells a parked car from a moving one.

A body is rounded panels with open wheel arches (the tyres and dark wheel-well liners show through),
a greenhouse of glass panes between roof pillars (rays mostly pass: little return through windows),
painted light, mid or dark (dark paint drops out away from normal incidence) and licence plates front and
rear (retro-reflective: bright returns).
"""

from dataclasses import asdict, dataclass

import numpy as np

from mapping.simulation.meshes import Mesh, boxes, cylinder, prism, rounded_box

KINDS = ("car", "van", "truck", "bus")
PAINTS = ("paint", "paint_mid", "paint_dark")
PAINT_SHARES = (0.45, 0.33, 0.22)  # light (white, silver, yellow), mid (grey, blue, red), dark (black, navy)
CAR_STYLES = ("sedan", "hatchback", "estate", "suv")
PLATE = (0.03, 0.52, 0.11)  # metres: depth, width, height of a licence plate
ARCH_GAP = 0.07  # metres between a tyre and its arch
TYRE_WIDTH = 0.22
PANEL_ROUNDNESS = 0.25  # superellipsoid exponent of body panels: near 0 a box, 1 an ellipsoid


@dataclass(frozen=True)
class VehicleBody:
    """One vehicle's shape. Lengths in metres; `cabin` = (start, end) of the greenhouse along the length as
    fractions from the rear; `rake` = (front, rear) horizontal run of the windscreen and rear window."""

    kind: str  # one of KINDS
    style: str  # sedan, hatchback, estate, suv, van, truck or bus
    length: float
    width: float
    height: float
    belt: float  # height of the window line
    clearance: float  # underside above the ground
    wheel_radius: float
    axles: tuple[float, ...]  # x of each axle
    cabin: tuple[float, float]
    rake: tuple[float, float]
    paint: str  # one of PAINTS
    cargo: float = 0.0  # trucks: length of the cargo box behind the cab; vans: 0 (one tall body)

    @property
    def dimensions(self) -> tuple[float, float, float]:
        return self.length, self.width, self.height

    def to_json(self) -> dict:
        return asdict(self)

    @staticmethod
    def from_json(data: dict) -> "VehicleBody":
        return VehicleBody(
            **{**data, "axles": tuple(data["axles"]), "cabin": tuple(data["cabin"]), "rake": tuple(data["rake"])}
        )


def _paint(rng: np.random.Generator) -> str:
    return str(PAINTS[rng.choice(len(PAINTS), p=PAINT_SHARES)])


def sample_vehicle(rng: np.random.Generator, kind: str) -> VehicleBody:
    """A vehicle of `kind` with dimensions drawn from real-world distributions: cars 3.6-5.0 m long,
    1.6-1.9 m wide, 1.4-1.6 m high (SUVs to 1.8 m); vans 4.8-6.2 x 1.9-2.1 x 1.9-2.6 m; trucks 6-10 m
    long, 2.3-2.55 m wide, 2.8-3.6 m high; buses 10-13.5 x 2.5-2.55 x 2.9-3.3 m."""
    paint = _paint(rng)
    if kind == "car":
        style = str(CAR_STYLES[rng.choice(4, p=(0.35, 0.3, 0.15, 0.2))])
        length = float(rng.uniform(3.6, 4.3) if style == "hatchback" else rng.uniform(4.2, 5.0))
        width = float(np.clip(1.6 + 0.21 * (length - 3.6) + rng.normal(0, 0.05), 1.6, 1.9))
        height = float(rng.uniform(1.6, 1.8) if style == "suv" else rng.uniform(1.4, 1.6))
        radius = float(rng.uniform(0.36, 0.40) if style == "suv" else rng.uniform(0.29, 0.34))
        overhang = (float(rng.uniform(0.7, 1.0)), float(rng.uniform(0.55, 1.0)))
        rear = {"sedan": 0.2, "hatchback": 0.04, "estate": 0.05, "suv": 0.06}[style] + rng.uniform(0, 0.05)
        front = float(rng.uniform(0.68, 0.74))
        rake = (
            float(rng.uniform(0.55, 0.8)),
            float(rng.uniform(0.35, 0.6) if style == "sedan" else rng.uniform(0.1, 0.3)),
        )
        belt = float(height * rng.uniform(0.58, 0.64))
        clearance = float(rng.uniform(0.14, 0.2) if style != "suv" else rng.uniform(0.19, 0.24))
        return VehicleBody(
            kind=kind,
            style=style,
            length=length,
            width=width,
            height=height,
            belt=belt,
            clearance=clearance,
            wheel_radius=radius,
            axles=_axles(length, overhang),
            cabin=(float(rear), front),
            rake=rake,
            paint=paint,
        )
    if kind == "van":
        length, height = float(rng.uniform(4.8, 6.2)), float(rng.uniform(1.9, 2.6))
        radius = float(rng.uniform(0.33, 0.37))
        return VehicleBody(
            kind=kind,
            style="van",
            length=length,
            width=float(rng.uniform(1.9, 2.1)),
            height=height,
            belt=float(rng.uniform(1.0, 1.15)),
            clearance=float(rng.uniform(0.16, 0.22)),
            wheel_radius=radius,
            axles=_axles(length, (0.8, float(rng.uniform(0.7, 1.1)))),
            cabin=(0.0, float(1 - rng.uniform(0.75, 1.0) / length)),
            rake=(float(rng.uniform(0.5, 0.8)), 0.0),
            paint=paint,
        )
    if kind == "truck":
        length, height = float(rng.uniform(6.0, 10.0)), float(rng.uniform(2.8, 3.6))
        axles = _axles(length, (1.2, float(rng.uniform(1.0, 2.0))))
        rear_axle = axles[0] + (1.35 if length > 8 else 0.0)
        return VehicleBody(
            kind=kind,
            style="truck",
            length=length,
            width=float(rng.uniform(2.3, 2.55)),
            height=height,
            belt=float(rng.uniform(1.35, 1.55)),
            clearance=0.3,
            wheel_radius=float(rng.uniform(0.45, 0.5)),
            axles=(axles[0], rear_axle, axles[1]) if length > 8 else axles,
            cabin=(0.0, 1.0),
            rake=(float(rng.uniform(0.1, 0.3)), 0.0),
            paint=paint,
            cargo=float(length - rng.uniform(2.0, 2.4) - 0.3),
        )
    if kind == "bus":
        length = float(rng.uniform(10.0, 13.5))
        return VehicleBody(
            kind=kind,
            style="bus",
            length=length,
            width=float(rng.uniform(2.5, 2.55)),
            height=float(rng.uniform(2.9, 3.3)),
            belt=float(rng.uniform(1.0, 1.2)),
            clearance=0.3,
            wheel_radius=0.5,
            axles=_axles(length, (2.6, float(rng.uniform(2.8, 3.6)))),
            cabin=(0.02, 0.99),
            rake=(0.15, 0.05),
            paint=str(PAINTS[rng.choice(2)]),
        )
    raise ValueError(f"unknown vehicle kind {kind!r}; choose one of {', '.join(KINDS)}")


def _axles(length: float, overhang: tuple[float, float]) -> tuple[float, float]:
    """(rear, front) axle x for front and rear overhangs (metres) of a vehicle `length` long."""
    return (-length / 2 + overhang[1], length / 2 - overhang[0])


def _arched_body(body: VehicleBody, top: float) -> Mesh:
    """The body below `top`: a full-length upper panel above the wheel arches and lower panels between the
    arches, leaving each wheel open to the side; dark liners close the arches' inner side."""
    half_l, half_w, r = body.length / 2, body.width / 2, body.wheel_radius
    arch = 2 * r + ARCH_GAP
    parts = [_panel([0, 0], body.length, body.width, arch - 0.05, top, body.paint)]
    edges = [-half_l] + [e for x in sorted(body.axles) for e in (x - r - ARCH_GAP, x + r + ARCH_GAP)] + [half_l]
    for x0, x1 in zip(edges[::2], edges[1::2], strict=True):
        if x1 - x0 > 0.05:
            parts.append(_panel([(x0 + x1) / 2, 0], x1 - x0, body.width, body.clearance, arch, body.paint))
    liner = body.width - 2 * (TYRE_WIDTH + 0.12)
    for x in body.axles:
        parts.append(boxes([[x, 0, (0.9 * r + arch) / 2]], [[2 * (r + ARCH_GAP), liner, arch - 0.9 * r]], 0.0, "tyre"))
        for side in (-1, 1):
            wheel = cylinder(r, TYRE_WIDTH, 14, "tyre", axis="y")
            parts.append(wheel.transformed(np.eye(3), [x, side * (half_w - 0.04 - TYRE_WIDTH / 2), r]))
    plate_z = body.clearance + 0.5 * (arch - body.clearance) + 0.05
    for sign in (-1, 1):
        parts.append(boxes([[sign * (half_l - PLATE[0] / 2 + 0.005), 0, plate_z]], [PLATE], 0.0, "plate"))
    return Mesh.concatenate(parts)


def _panel(centre_xy, length: float, width: float, z0: float, z1: float, material: str) -> Mesh:
    """A rounded panel block of `length` x `width` between heights `z0` and `z1` metres."""
    return rounded_box(
        [centre_xy[0], centre_xy[1], (z0 + z1) / 2], [length, width, z1 - z0], PANEL_ROUNDNESS, material, subdivisions=2
    )


def _greenhouse(body: VehicleBody, x0: float, x1: float, z0: float, z1: float, pillars: int) -> Mesh:
    """Glass between heights `z0` and `z1` from x0 to x1 (raked by `body.rake`, narrowing to the roof), a
    painted roof on top and `pillars` + 2 painted pillars (front and rear edges included) between them."""
    half_w = body.width / 2 - 0.03
    top_w = half_w - 0.1 * (z1 - z0)
    front_run, rear_run = body.rake
    top0, top1 = x0 + rear_run, x1 - front_run

    def ring(xa: float, xb: float, w: float, z: float) -> np.ndarray:
        return np.array([[xa, -w, z], [xb, -w, z], [xb, w, z], [xa, w, z]])

    glass = prism(
        ring(x0 + 0.03, x1 - 0.03, half_w - 0.03, z0), ring(top0 + 0.03, top1 - 0.03, top_w - 0.03, z1), "glass"
    )
    roof = prism(ring(top0 - 0.02, top1 + 0.02, top_w + 0.01, z1 - 0.07), ring(top0, top1, top_w, z1), body.paint)
    parts = [glass, roof]
    for u in np.linspace(0, 1, pillars + 2):
        low = x0 + u * (x1 - x0)
        high = top0 + u * (top1 - top0)
        thick = 0.09 if 0 < u < 1 else 0.12
        for side in (-1, 1):
            parts.append(_strut([low, side * half_w, z0 - 0.02], [high, side * top_w, z1 - 0.03], thick, body.paint))
    return Mesh.concatenate(parts)


def _strut(a, b, thickness: float, material: str) -> Mesh:
    """A slim four-sided bar from point `a` to point `b` (both (3,) metres), square `thickness` in x and y."""
    h = thickness / 2
    square = np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])
    return prism(square + np.asarray(a, dtype=np.float64), square + np.asarray(b, dtype=np.float64), material)


def vehicle_mesh(body: VehicleBody) -> Mesh:
    """The vehicle in its own frame; every vertex inside the (length, width, height) box plus a few cm."""
    half_l = body.length / 2
    x0, x1 = -half_l + body.cabin[0] * body.length, -half_l + body.cabin[1] * body.length
    parts = [_arched_body(body, body.belt)]
    if body.style in CAR_STYLES:
        parts.append(_greenhouse(body, x0, x1, body.belt, body.height, 1 if body.style == "sedan" else 2))
    elif body.style == "van":
        cargo_end = x1 - body.rake[0]
        doors = cargo_end - 0.9
        parts.append(_panel([(x0 + doors) / 2, 0], doors - x0, body.width, body.belt - 0.05, body.height, body.paint))
        parts.append(_greenhouse(body, doors, x1, body.belt, body.height - 0.08, 0))
    elif body.style == "truck":
        cab_start = -half_l + body.cargo + 0.3
        parts.append(
            _panel(
                [(-half_l + cab_start - 0.3) / 2, 0],
                body.cargo,
                body.width,
                body.belt - 0.35,
                body.height,
                body.paint if body.paint != "paint_dark" else "paint",
            )
        )
        cab_top = min(body.height - 0.2, 2.7)
        parts.append(
            _panel(
                [(cab_start + half_l - 1.0) / 2, 0],
                half_l - 1.0 - cab_start,
                body.width,
                body.belt - 0.05,
                cab_top,
                body.paint,
            )
        )
        parts.append(_greenhouse(body, half_l - 1.1, half_l - 0.08, body.belt, cab_top, 0))
    else:
        parts.append(_greenhouse(body, x0, x1, body.belt, body.height - 0.35, int(body.length // 1.3)))
        parts.append(_panel([0, 0], body.length, body.width, body.height - 0.4, body.height, body.paint))
    return Mesh.concatenate(parts)
