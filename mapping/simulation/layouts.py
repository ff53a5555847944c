"""Street layouts, one drawn per seed: a right-angled grid, an angled grid, a curving main road crossed by side
streets at angles, and a multi-lane arterial with dense stop-and-go traffic.

Each generator lays its streets out in its own frame around the point where the ego is at the end of the first
sweep (on `ego_street` at arc length `ego_s`, driving along the arc length); `drive` moves the layout so that
point is the world origin. Streets reach `extent` metres from it. Parallel streets are 70-130 m apart (60-150
along the curving road); streets never meet at less than 35 degrees or run close at a shallow angle. The ego's
street has parking lanes (the arterial half the time).
"""

from dataclasses import dataclass, replace

import numpy as np

from mapping.simulation.paths import Path
from mapping.simulation.streets import VERGE_SHARE, Street

LAYOUTS = ("grid", "angled", "curved", "arterial")
SPACING = (70.0, 130.0)  # metres between parallel streets
FIRST_CROSSING = (45.0, 90.0)  # metres from the ego's start to the first cross street ahead
MIN_CROSSING = np.deg2rad(35.0)
CLEARANCE = 25.0  # metres between the sidewalks of streets that do not cross
SIDE_REACH = (200.0, 350.0)  # metres side streets reach from the main road they cross


@dataclass
class Layout:
    """Streets in the layout's frame and where and how the ego drives in them."""

    name: str
    streets: list[Street]
    ego_street: int
    ego_s: float  # arc length on the ego street at the end of the first sweep, metres
    ego_lane: int  # 0 next to the centre line
    turn_probability: float  # of the ego turning at a junction
    dense: bool  # queues in every lane, stopping and going


def generate_layout(rng: np.random.Generator, name: str, extent: float) -> Layout:
    """The layout `name` (one of LAYOUTS) reaching `extent` metres from the ego's start."""
    return {"grid": _grid, "angled": _angled, "curved": _curved, "arterial": _arterial}[name](rng, extent)


def _street(rng: np.random.Generator, centre: Path, lanes: int = 1, parking: float = 0.75) -> Street:
    """A street along `centre` with a random sidewalk (3-4.5 m), maybe a verge, parking lanes with chance `parking`."""
    sidewalk = float(rng.uniform(3.0, 4.5))
    verge = float(rng.uniform(1.2, 0.45 * sidewalk)) if rng.random() < VERGE_SHARE else 0.0
    return Street(centre, bool(rng.random() < parking), sidewalk, verge, lanes)


def _line(through: np.ndarray, heading: float, extent: float) -> Path:
    """A straight centre line through `through` (2,) heading `heading`, reaching `extent` metres from the origin
    both ways (the layout origin is the ego's start)."""
    direction = np.array([np.cos(heading), np.sin(heading)])
    back = extent + float(np.dot(through, direction))
    return Path.from_pieces(through - back * direction, heading, np.array([back + extent]), np.zeros(1))


def _offsets(rng: np.random.Generator, first: float, extent: float, spacing: tuple[float, float]) -> list[float]:
    """Positions from `first` on, forwards and backwards, `spacing` metres apart, covering +-`extent`."""
    forward, backward = [first], [first - rng.uniform(*spacing)]
    while forward[-1] < extent:
        forward.append(forward[-1] + rng.uniform(*spacing))
    while backward[-1] > -extent:
        backward.append(backward[-1] - rng.uniform(*spacing))
    return sorted(backward + forward)


def _grid(rng: np.random.Generator, extent: float) -> Layout:
    """Streets along x and along y; the ego street along x through the origin, with parking."""
    along_x = [_street(rng, _line(np.array([0.0, y]), 0.0, extent)) for y in _offsets(rng, 0.0, extent, SPACING)]
    crossings = _offsets(rng, float(rng.uniform(*FIRST_CROSSING)), extent, SPACING)
    along_y = [_street(rng, _line(np.array([x, 0.0]), np.pi / 2, extent)) for x in crossings]
    ego = next(k for k, street in enumerate(along_x) if abs(street.centre.xy[0, 1]) < 1e-9)
    along_x[ego] = replace(along_x[ego], parking=True)
    return Layout("grid", along_x + along_y, ego, extent, 0, 0.45, False)


def _angled(rng: np.random.Generator, extent: float) -> Layout:
    """Two families of parallel straight streets meeting at 55-75 degrees (blocks are parallelograms)."""
    angle = float(rng.uniform(np.deg2rad(55), np.deg2rad(75))) * rng.choice([-1.0, 1.0])
    angle = angle if rng.random() < 0.5 else np.pi - angle
    first = _offsets(rng, 0.0, extent, SPACING)
    family = [_street(rng, _line(np.array([0.0, y]), 0.0, extent)) for y in first]
    spacing = (SPACING[0] / abs(np.sin(angle)), SPACING[1] / abs(np.sin(angle)))
    crossings = _offsets(rng, float(rng.uniform(*FIRST_CROSSING)), extent, spacing)
    other = [_street(rng, _line(np.array([x, 0.0]), angle, extent)) for x in crossings]
    ego = next(k for k, street in enumerate(family) if abs(street.centre.xy[0, 1]) < 1e-9)
    family[ego] = replace(family[ego], parking=True)
    return Layout("angled", family + other, ego, extent, 0, 0.45, False)


def _meander(rng: np.random.Generator, extent: float, radius: tuple[float, float], turn: tuple[float, float]) -> Path:
    """A main road of straights and arcs (`radius` metres, `turn` radians each, to either side but keeping its
    heading within 75 degrees of its start), 2 `extent` long; an arc begins 5-40 m past its middle."""
    lengths, curvatures, heading = [extent + rng.uniform(5, 40)], [0.0], 0.0
    total = lengths[0]
    while total < 2 * extent:
        angle = rng.uniform(*turn) * rng.choice([-1.0, 1.0])
        angle = -angle if abs(heading + angle) > np.deg2rad(75) else angle
        r = rng.uniform(*radius)
        lengths += [r * abs(angle), rng.uniform(20, 90)]
        curvatures += [np.sign(angle) / r, 0.0]
        heading += angle
        total += lengths[-2] + lengths[-1]
    return Path.from_pieces(np.zeros(2), 0.0, np.array(lengths), np.array(curvatures))


def _side_streets(
    rng: np.random.Generator, main: Street, ego_s: float, extent: float, spacing: tuple[float, float]
) -> list[Street]:
    """Straight streets crossing `main` at 55-125 degrees, every `spacing` metres along it (the first 45-90 m
    past `ego_s`), reaching `SIDE_REACH` metres to either side, or to one side (T junctions, a third). Candidates
    that would run close to an accepted street at a shallow angle are dropped."""
    streets = [main]
    for offset in _offsets(rng, rng.uniform(*FIRST_CROSSING), extent, spacing):
        s = ego_s + offset
        if not 0 < s < main.length:
            continue
        through = main.point(np.array([s]), np.zeros(1))[0]
        heading = float(main.heading(np.array([s]))[0] + rng.uniform(np.deg2rad(55), np.deg2rad(125)))
        reach = (
            rng.uniform(*SIDE_REACH, 2) * ([0.0, 1.0] if rng.random() < 1 / 3 else [1.0, 1.0])[:: rng.choice([-1, 1])]
        )
        direction = np.array([np.cos(heading), np.sin(heading)])
        centre = Path.from_pieces(through - reach[0] * direction, heading, np.array([reach.sum()]), np.zeros(1))
        candidate = _street(rng, centre)
        if _clear_of(candidate, streets):
            streets.append(candidate)
    return streets[1:]


def _clear_of(candidate: Street, streets: list[Street]) -> bool:
    """Whether `candidate` stays `CLEARANCE` metres clear of every street in `streets` wherever they meet at less
    than `MIN_CROSSING`."""
    samples = candidate.centre.xy[::32]
    heading = candidate.centre.heading[::32]
    for street in streets:
        s, d = street.project(samples)
        near = (s >= 0) & (s <= street.length) & (np.abs(d) < street.half_width + candidate.half_width + CLEARANCE)
        shallow = np.abs(np.sin(street.heading(s[near]) - heading[near])) < np.sin(MIN_CROSSING)
        if shallow.any():
            return False
    return True


def _curved(rng: np.random.Generator, extent: float) -> Layout:
    """A meandering main road (arcs of 40-120 m radius turning 35-75 degrees) crossed by side streets at angles."""
    centre = _meander(rng, extent, (40.0, 120.0), (np.deg2rad(35), np.deg2rad(75)))
    main = _street(rng, centre, parking=1.0)
    streets = [main] + _side_streets(rng, main, extent, extent, (60.0, 150.0))
    return Layout("curved", streets, 0, extent, 0, 0.3, False)


def _arterial(rng: np.random.Generator, extent: float) -> Layout:
    """A gently curving arterial of 2-3 lanes a direction, crossed by one-lane streets; dense traffic."""
    lanes = int(rng.integers(2, 4))
    centre = _meander(rng, extent, (250.0, 700.0), (np.deg2rad(8), np.deg2rad(25)))
    main = _street(rng, centre, lanes, parking=0.5)
    streets = [main] + _side_streets(rng, main, extent, extent, (90.0, 200.0))
    return Layout("arterial", streets, 0, extent, int(rng.integers(0, lanes)), 0.1, True)
