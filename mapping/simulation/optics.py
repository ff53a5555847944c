"""How a ray's hit becomes a return: porous foliage, glass, dropout, range noise, mixed pixels, intensity.

Inputs are per ray: the hit distance `t` (R,) metres along the unit direction, the hit material (R,)
(index of `meshes.MATERIALS`) and `cos_incidence` (R,) between the ray and the surface normal. Outputs
are per ray too, so the caster can keep labels, times and directions aligned.

Whether a ray returns or passes through is decided by values that are uniform for each ray but correlated
from one firing of a laser to the next (`ring_uniform`): lost returns come in runs along a ring, as on real
scans (a dark car, a window, a stretch of glass), not as scattered single pixels.
"""

import numpy as np
from scipy.signal import lfilter
from scipy.special import ndtr

from mapping.simulation.meshes import MATERIAL_ID, MATERIALS, POROUS, RETROREFLECTIVE, SPECULAR, TRANSMISSION
from mapping.simulation.sensors import Sensor

ALBEDO = np.array(list(MATERIALS.values()))
_SPECULAR = np.isin(np.arange(len(MATERIALS)), [MATERIAL_ID[m] for m in SPECULAR])
_RETRO = np.isin(np.arange(len(MATERIALS)), [MATERIAL_ID[m] for m in RETROREFLECTIVE])
_TRANSMISSION = np.zeros(len(MATERIALS))
_TRANSMISSION[[MATERIAL_ID[m] for m in TRANSMISSION]] = list(TRANSMISSION.values())
_DEPTH = np.zeros(len(MATERIALS))
_DEPTH[[MATERIAL_ID[m] for m in POROUS]] = list(POROUS.values())
POROUS_PASS = 0.2  # share of rays entering foliage that leave it without a return
SIGNAL_SCALE = 0.03  # signal at which a return survives with probability 1 - 1/e
MIXED_JUMP, MIXED_SHARE = 0.5, 0.35  # metres between neighbouring hits that makes a mixed pixel, and how often
RING_CORRELATION = 0.95  # correlation of the return/pass draws of a laser's consecutive firings
NEAR_FIELD_POWER = 5  # how sharply returns fade inside the near field
KITTI_FULL_RANGE = 30.0  # metres: beyond this the uncalibrated KITTI-style intensity falls as 1/range


def ring_uniform(shape: tuple[int, int], rng: np.random.Generator, correlation: float = RING_CORRELATION) -> np.ndarray:
    """(G,B) values uniform in [0, 1): for each laser (column) a Gaussian AR(1) series over its G firings with
    lag-one `correlation`, through the normal CDF."""
    noise = rng.standard_normal(shape)
    noise[0] /= np.sqrt(1 - correlation**2)  # start in the stationary distribution
    return ndtr(lfilter([np.sqrt(1 - correlation**2)], [1.0, -correlation], noise, axis=0))


def penetrate(
    t: np.ndarray, material: np.ndarray, rng: np.random.Generator, chance: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Hit distances moved into porous volumes by an exponential depth, and a mask of rays that pass through unseen
    (where `chance`, uniform values (R,), default fresh draws, falls below the material's pass share).

    A fresh draw each scan: foliage returns speckle that changes from scan to scan, while glass lets
    most rays through (they return nothing).
    """
    depth = _DEPTH[material]
    porous = depth > 0
    t = t.copy()
    t[porous] += np.minimum(rng.exponential(1.0, int(porous.sum())), 3.0) * depth[porous]
    chance = rng.random(len(t)) if chance is None else chance
    passes = chance < np.where(porous, POROUS_PASS, _TRANSMISSION[material])
    return t, passes


def mix_edges(t: np.ndarray, same_surface_kind: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(G,B) distances where, between consecutive firings of one laser, the far hit of a depth edge is pulled
    part way towards the near one (a footprint that straddles the edge). `same_surface_kind` (G-1,B) says
    which neighbour pairs may mix (both static)."""
    t = t.copy()
    a, b = t[:-1], t[1:]
    both = same_surface_kind & np.isfinite(a) & np.isfinite(b)
    edge = both & (np.abs(np.where(both, a, 0.0) - np.where(both, b, 0.0)) > MIXED_JUMP)
    edge &= rng.random(edge.shape) < MIXED_SHARE
    group, beam = np.nonzero(edge)
    far_is_next = b[group, beam] > a[group, beam]
    far_group = np.where(far_is_next, group + 1, group)
    near = np.minimum(a[group, beam], b[group, beam])
    far = np.maximum(a[group, beam], b[group, beam])
    t[far_group, beam] = near + rng.uniform(0.1, 0.9, len(group)) * (far - near)
    return t


def keep_probability(sensor: Sensor, t: np.ndarray, material: np.ndarray, cos_incidence: np.ndarray) -> np.ndarray:
    """Chance (R,) that a hit returns: the received signal (albedo, incidence, range) against the detector,
    with specular surfaces (paint, glass, metal) losing their return fast away from normal incidence, and
    the near field (closer than `sensor.near_field`, where the return spot misses the receiver) weak."""
    cos = np.clip(cos_incidence, 0.02, 1.0)
    effective = ALBEDO[material] * np.where(_SPECULAR[material], cos**4, cos)
    effective = np.where(_RETRO[material], 1.0, effective)
    signal = effective * (0.5 * sensor.max_range / np.maximum(t, 1e-3)) ** 2
    near = np.minimum(1.0, t / sensor.near_field) ** NEAR_FIELD_POWER
    return (1 - sensor.dropout) * (1 - np.exp(-signal / SIGNAL_SCALE)) * near


def range_noise(sensor: Sensor, t: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Noise (R,) metres along each ray: a floor, growth with range, and the beam footprint smeared over a
    surface seen at grazing incidence."""
    cos = np.clip(cos_incidence, 0.3, 1.0)
    footprint = t * sensor.divergence / 2 * np.sqrt(1 - cos**2) / cos
    sigma = np.sqrt(sensor.range_noise**2 + (sensor.noise_per_metre * t) ** 2 + footprint**2)
    return rng.normal(0.0, 1.0, len(t)) * sigma


def intensity(
    sensor: Sensor, t: np.ndarray, material: np.ndarray, cos_incidence: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """Intensity (R,) in [0, 1] on the sensor's own scale.

    "kitti": 0.75 sqrt(albedo), about 0.26 on asphalt and 0.4 on walls, full to 30 m and falling with range
    (faster at grazing incidence), retro-reflectors near 1, in steps of 0.01 as KITTI stores it.
    "reflectivity": Ouster's calibrated reflectivity / 255 (a diffuse surface of albedo a reads 100 a / 255,
    retro-reflectors above 100).
    """
    albedo = ALBEDO[material]
    retro = _RETRO[material]
    if sensor.intensity_model == "reflectivity":
        value = np.where(retro, rng.uniform(0.5, 1.0, len(t)), albedo * 100 / 255) * rng.lognormal(0, 0.25, len(t))
        return np.clip(np.round(value * 255) / 255, 0, 1)
    base = np.where(retro, 1.0, 0.75 * np.sqrt(albedo))
    falloff = np.minimum(1.0, np.clip(cos_incidence, 0.01, 1) ** 0.25 * KITTI_FULL_RANGE / np.maximum(t, 1e-3))
    value = base * falloff + rng.normal(0, 0.03, len(t))
    return np.clip(np.round(value, 2), 0, 1)
