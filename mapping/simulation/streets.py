"""Streets and the network they form: where any point lies in it (road, sidewalk, lot; which street, how far
along and across it), the junctions, the painted lines.

A street is a centre line (`paths.Path`, straight or curved) with `lanes` 3.5 m lanes a direction, an
optional 2.3 m parking lane on each side, a 15 cm kerb and a sidewalk (part of it a grass verge). Traffic
keeps right: the lanes right of the centre line run along the arc length, those left of it against it.
Coordinates are metres in the world frame; `d` is the signed offset left of a centre line.
"""

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy.spatial import cKDTree

from mapping.simulation.ground import GRASS, ROAD, WALK
from mapping.simulation.paths import SAMPLE_SPACING, Path

LANE_WIDTH = 3.5
PARKING_WIDTH = 2.3
KERB_MARGIN = 0.4  # metres of asphalt between the outer lane and the kerb where there is no parking lane
CURB_HEIGHT = 0.15
VERGE_SHARE = 0.35  # streets with a grass verge (and trees along it)
LINE_HALF_WIDTH = 0.06  # painted lines are 12 cm wide
DASH = 3.0  # metres painted, then as much left blank
INDEX_CELL = 4.0  # metres: cells of the lookup of the streets near a point
SLOTS = 2  # streets a lookup cell remembers (two meet at a junction)


@dataclass(frozen=True)
class Street:
    """One street: its centre line and cross-section (metres)."""

    centre: Path
    parking: bool
    sidewalk: float
    verge: float = 0.0  # grass between the kerb and the footway (part of the sidewalk width)
    lanes: int = 1  # a direction

    @property
    def length(self) -> float:
        return self.centre.length

    @property
    def half_road(self) -> float:
        """Centre line to kerb, metres."""
        return self.lanes * LANE_WIDTH + (PARKING_WIDTH if self.parking else KERB_MARGIN)

    @property
    def half_width(self) -> float:
        """Centre line to the back of the sidewalk, metres."""
        return self.half_road + self.sidewalk

    @property
    def parking_offset(self) -> float:
        """Centre line to the middle of a parking lane, metres."""
        return self.lanes * LANE_WIDTH + PARKING_WIDTH / 2

    def lane_offset(self, lane: int) -> float:
        """Centre line to the middle of lane `lane` (0 next to the centre line; beyond the last: the last), metres."""
        return (min(lane, self.lanes - 1) + 0.5) * LANE_WIDTH

    def point(self, s: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(N,2) world xy at arc length `s` and offset `d` left of the centre line."""
        return self.centre.beside(s, d)

    def heading(self, s: np.ndarray) -> np.ndarray:
        """Heading (radians) of the centre line at arc length `s`."""
        return self.centre.at(s)[2]

    @cached_property
    def _tree(self) -> cKDTree:
        return cKDTree(self.centre.xy)

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(s, d) of points (N,2) from this street's nearest centre-line sample (s < 0 or > length beyond its ends)."""
        xy = np.atleast_2d(xy)
        _, index = self._tree.query(xy)
        heading = self.centre.heading[index]
        offset = xy - self.centre.xy[index]
        along = offset[:, 0] * np.cos(heading) + offset[:, 1] * np.sin(heading)
        across = offset[:, 1] * np.cos(heading) - offset[:, 0] * np.sin(heading)
        return self.centre.s[index] + along, across

    def transformed(self, angle: float, shift: np.ndarray) -> "Street":
        return Street(self.centre.transformed(angle, shift), self.parking, self.sidewalk, self.verge, self.lanes)


@dataclass(frozen=True)
class Junction:
    """Where two streets' centre lines cross (or one ends on the other): centre (2,), the streets' indices and the
    arc length of the crossing on each."""

    centre: np.ndarray
    streets: tuple[int, int]
    s: tuple[float, float]

    def other(self, street: int) -> tuple[int, float]:
        """(index, arc length here) of the street that is not `street`."""
        k = 1 if self.streets[0] == street else 0
        return self.streets[k], self.s[k]

    def arc_length(self, street: int) -> float:
        return self.s[0] if self.streets[0] == street else self.s[1]


@dataclass
class Place:
    """Where points (N,) lie: the street whose road reaches nearest (`street`, -1 far from all), the arc length `s`
    and offset `d` (left) on it and its unit tangent (N,2); `kerb` = |d| - half road there (negative on its road,
    inf far away), `back` the least |d| - half width over the streets near (negative on a road or sidewalk), and
    `covering` how many streets' half widths cover the point (2 inside a junction)."""

    street: np.ndarray
    s: np.ndarray
    d: np.ndarray
    tangent: np.ndarray
    kerb: np.ndarray
    back: np.ndarray
    covering: np.ndarray

    @property
    def road(self) -> np.ndarray:
        return self.kerb < 0

    @property
    def walk(self) -> np.ndarray:
        return (self.back < 0) & (self.kerb >= 0)


class StreetNetwork:
    """Streets, their junctions and a lookup of the streets near any point."""

    def __init__(self, streets: list[Street], junctions: list[Junction] | None = None) -> None:
        self.streets = streets
        self.junctions = _junctions(streets, self._index) if junctions is None else junctions
        self._attributes = {  # one value a street, and a 0 at index -1 for points near no street
            name: np.array([getattr(street, name) for street in streets] + [0], dtype=np.float64)
            for name in ("half_road", "half_width", "verge", "lanes", "parking")
        }

    def transformed(self, angle: float, shift: np.ndarray) -> "StreetNetwork":
        """The network turned by `angle` radians about the origin, then moved by `shift` (2,) metres."""
        c, s = np.cos(angle), np.sin(angle)
        rotation = np.array([[c, -s], [s, c]])
        return StreetNetwork(
            [street.transformed(angle, shift) for street in self.streets],
            [Junction(rotation @ j.centre + shift, j.streets, j.s) for j in self.junctions],
        )

    def junctions_of(self, street: int) -> list[tuple[float, Junction]]:
        """(arc length on `street`, junction) of the junctions on `street`, in arc-length order."""
        return sorted(((j.arc_length(street), j) for j in self.junctions if street in j.streets), key=lambda x: x[0])

    def crossing_sine(self, junction: Junction) -> float:
        """|sin| of the angle between the two streets at `junction`."""
        (a, b), (sa, sb) = junction.streets, junction.s
        return float(abs(np.sin(self.streets[a].heading(sa) - self.streets[b].heading(sb))))

    @cached_property
    def _index(self) -> "_StreetIndex":
        return _StreetIndex(self.streets)

    def locate(self, x: np.ndarray, y: np.ndarray) -> Place:
        """Where points (x, y) (arrays of one shape, flattened) lie in the network."""
        xy = np.stack([np.ravel(x), np.ravel(y)], axis=1).astype(np.float64)
        candidates = self._index.candidates(xy)
        half_road, half_width = self._attributes["half_road"], self._attributes["half_width"]
        kerb = np.where(candidates["valid"], np.abs(candidates["d"]) - half_road[candidates["street"]], np.inf)
        back = np.where(candidates["valid"], np.abs(candidates["d"]) - half_width[candidates["street"]], np.inf)
        best = np.argmin(kerb, axis=0)
        rows = np.arange(len(xy))
        pick = {name: value[best, rows] for name, value in candidates.items()}
        return Place(
            np.where(pick["valid"], pick["street"], -1),
            pick["s"],
            pick["d"],
            pick["tangent"],
            kerb[best, rows],
            back.min(axis=0),
            (back < 0).sum(axis=0),
        )

    def surface_kind(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """`ground.ROAD`, `ground.WALK` or `ground.GRASS` (lots and verges) for points (x, y)."""
        return self.kind(self.locate(x, y)).reshape(np.shape(x))

    def kind(self, place: Place) -> np.ndarray:
        """`ground.ROAD`, `ground.WALK` or `ground.GRASS` (lots and verges) for located points."""
        verge = place.kerb < self._attributes["verge"][place.street]
        return np.where(place.road, ROAD, np.where(place.walk & ~verge, WALK, GRASS))

    def on_marking(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask of road points on painted lines, outside junctions: the centre line (dashed on one-lane
        streets, solid between two or more lanes a direction), dashed lines between lanes and solid lines at
        the road's edge (parking lanes, multi-lane roads); 3 m on, 3 m off, 12 cm wide."""
        place = self.locate(x, y)
        lanes = self._attributes["lanes"][place.street]
        offset = np.abs(place.d)
        dashed = np.mod(place.s, 2 * DASH) < DASH
        line = np.rint(offset / LANE_WIDTH)
        on_line = np.abs(offset - line * LANE_WIDTH) < LINE_HALF_WIDTH
        centre = on_line & (line == 0) & (dashed | (lanes > 1))
        between = on_line & (line >= 1) & (line < lanes) & dashed
        edge = on_line & (line == lanes) & ((self._attributes["parking"][place.street] > 0) | (lanes > 1))
        marked = place.road & (place.covering == 1) & (centre | between | edge)
        return marked.reshape(np.shape(x))


class _StreetIndex:
    """A raster of `INDEX_CELL` cells, each remembering up to `SLOTS` streets whose half width (plus a cell) reaches
    it and a centre-line sample of each near the cell; points refine that sample by two steps along the tangent."""

    def __init__(self, streets: list[Street]) -> None:
        self.xy = np.concatenate([street.centre.xy for street in streets])
        heading = np.concatenate([street.centre.heading for street in streets])
        self.tangent = np.stack([np.cos(heading), np.sin(heading)], axis=1)
        self.s = np.concatenate([street.centre.s for street in streets])
        counts = np.array([len(street.centre.s) for street in streets])
        self.first = np.concatenate([[0], np.cumsum(counts)[:-1]])
        self.last = self.first + counts - 1
        self.length = np.array([street.length for street in streets])
        reach = max(street.half_width for street in streets) + 2 * INDEX_CELL
        self.origin = self.xy.min(axis=0) - reach
        self.shape = tuple(np.ceil((self.xy.max(axis=0) + reach - self.origin) / INDEX_CELL).astype(int) + 1)
        self.street = np.full((SLOTS, self.shape[0] * self.shape[1]), -1, dtype=np.int32)
        self.sample = np.zeros((SLOTS, self.shape[0] * self.shape[1]), dtype=np.int64)
        for index, street in enumerate(streets):
            self._add(index, street)

    def _cell(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(flat cell index, inside the raster) of points (N,2)."""
        cell = np.floor((xy - self.origin) / INDEX_CELL).astype(np.int64)
        inside = (cell >= 0).all(axis=1) & (cell[:, 0] < self.shape[0]) & (cell[:, 1] < self.shape[1])
        cell = np.clip(cell, 0, np.array(self.shape) - 1)
        return cell[:, 0] * self.shape[1] + cell[:, 1], inside

    def _add(self, index: int, street: Street) -> None:
        """Mark the cells the street's half width reaches (plus a cell), by sampling it in its own frame."""
        step = INDEX_CELL / 2
        s = np.append(np.arange(0.0, street.length, step), street.length)
        reach = street.half_width + INDEX_CELL
        d = np.linspace(-reach, reach, int(np.ceil(2 * reach / step)) + 1)
        ss, dd = np.meshgrid(s, d, indexing="ij")
        cell, inside = self._cell(street.point(ss.ravel(), dd.ravel()))
        sample = self.first[index] + np.rint(ss.ravel() / SAMPLE_SPACING).astype(np.int64)
        cell, first = np.unique(cell[inside], return_index=True)
        sample = np.minimum(sample[inside][first], self.last[index])
        for slot in range(SLOTS):
            free = self.street[slot, cell] < 0
            self.street[slot, cell[free]] = index
            self.sample[slot, cell[free]] = sample[free]
            cell, sample = cell[~free], sample[~free]

    def candidates(self, xy: np.ndarray) -> dict[str, np.ndarray]:
        """Per slot and point (SLOTS, N): street, valid (a street there and the point within its ends), s, d,
        tangent (SLOTS, N, 2)."""
        cell, inside = self._cell(xy)
        street = np.where(inside, self.street[:, cell], -1)
        sample = self.sample[:, cell]
        known = street >= 0
        first, last = self.first[np.maximum(street, 0)], self.last[np.maximum(street, 0)]
        for _ in range(2):
            along = np.einsum("knj,knj->kn", xy - self.xy[sample], self.tangent[sample])
            sample = np.clip(sample + np.rint(along / SAMPLE_SPACING).astype(np.int64), first, last)
        offset = xy - self.xy[sample]
        tangent = self.tangent[sample]
        s = self.s[sample] + np.einsum("knj,knj->kn", offset, tangent)
        d = tangent[..., 0] * offset[..., 1] - tangent[..., 1] * offset[..., 0]
        valid = known & (s >= 0) & (s <= self.length[np.maximum(street, 0)])
        return {"street": np.maximum(street, 0), "valid": valid, "s": s, "d": d, "tangent": tangent}


def _junctions(streets: list[Street], index: "_StreetIndex") -> list[Junction]:
    """Every crossing of two centre lines (a change of side along one, in the other's frame), and every end of a
    centre line lying on another; found through `index` from 2 m samples of each centre line."""
    found: dict[tuple[int, int], list[tuple[float, float]]] = {}
    for b, street in enumerate(streets):
        samples = np.unique(np.append(np.arange(0, len(street.centre.s), 8), len(street.centre.s) - 1))
        s_b = street.centre.s[samples]
        near = index.candidates(street.centre.xy[samples])
        for slot in range(SLOTS):
            a, d, s_a = near["street"][slot], near["d"][slot], near["s"][slot]
            valid = near["valid"][slot] & (a != b) & (np.abs(d) < 3.0)  # a far bend can flip the side: keep near
            crossing = valid[:-1] & valid[1:] & (a[:-1] == a[1:]) & (np.sign(d[:-1]) != np.sign(d[1:]))
            for k in np.nonzero(crossing & (a[:-1] < b))[0]:
                f = d[k] / (d[k] - d[k + 1])
                found.setdefault((int(a[k]), b), []).append(
                    (s_a[k] + f * (s_a[k + 1] - s_a[k]), s_b[k] + f * (s_b[k + 1] - s_b[k]))
                )
            for k in (0, len(samples) - 1):  # this street ends on street a
                if valid[k] and abs(d[k]) < 1.0:
                    key = (int(a[k]), b) if a[k] < b else (b, int(a[k]))
                    pair = (s_a[k], s_b[k]) if a[k] < b else (s_b[k], s_a[k])
                    found.setdefault(key, []).append(pair)
    out = []
    for (a, b), pairs in sorted(found.items()):
        kept: list[tuple[float, float]] = []
        for pair in sorted(pairs):
            if not any(abs(pair[0] - other[0]) < 5.0 for other in kept):
                kept.append(pair)
        out += [
            Junction(streets[a].point(np.array([sa]), np.zeros(1))[0], (a, b), (float(sa), float(sb)))
            for sa, sb in kept
        ]
    return out
