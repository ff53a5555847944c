"""Casting one sweep: every ray leaves the sensor pose of its own firing time, agents stand where they are then.

Two Open3D RaycastingScenes do the work, each hit by one `cast_rays` call a scan:
- the static scene (built once a drive) gets all rays of the sweep in world coordinates;
- the agent atlas holds every agent shape (and each pedestrian gait pose) once, far apart; each ray
  that may meet an agent is moved into that agent's body frame at the ray's own time (and onto the
  atlas entry of its gait pose), so agent motion within the sweep is exact per ray, not sliced.
The nearer hit wins. Hits from the atlas farther than the sensor's range are ignored, which is why
atlas entries sit further apart than any range.
"""

from dataclasses import dataclass

import numpy as np

from mapping.io.semantic_kitti import STATIC
from mapping.simulation.agents import MOVING_SPEED, PEDESTRIAN_HEIGHTS, Agent
from mapping.simulation.geometry import rotation_matrices
from mapping.simulation.meshes import MATERIAL_ID, REFLECTIVITY, Mesh
from mapping.simulation.sensors import Sensor
from mapping.simulation.shapes import (
    GAIT_POSES,
    MAX_SWING,
    STRIDE,
    VEHICLES,
    cyclist_mesh,
    pedestrian_mesh,
    vehicle_mesh,
)
from mapping.simulation.streets import StreetGrid
from mapping.simulation.trajectory import Trajectory

MARKING_REFLECTIVITY = 0.7  # road paint
ATLAS_SPACING = 700.0


def _scene(mesh: Mesh):
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(mesh.vertices.astype(np.float32)), o3d.core.Tensor(mesh.triangles.astype(np.uint32))
    )
    return scene


def _cast(scene, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t_hit (R,), primitive id (R,), unit normal (R,3)) for rays from `origins` along unit `directions`."""
    import open3d as o3d

    rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
    result = scene.cast_rays(o3d.core.Tensor(rays))
    return result["t_hit"].numpy(), result["primitive_ids"].numpy(), result["primitive_normals"].numpy()


class AgentAtlas:
    """Every agent shape once, in its own frame, on a lattice `ATLAS_SPACING` metres apart, in one scene."""

    def __init__(self) -> None:
        meshes = {name: vehicle_mesh(spec) for name, spec in VEHICLES.items()}
        meshes["cyclist"] = cyclist_mesh()
        swings = np.linspace(-MAX_SWING, MAX_SWING, GAIT_POSES)
        for h, height in enumerate(PEDESTRIAN_HEIGHTS):
            for g, swing in enumerate(swings):
                meshes[f"pedestrian_{h}/{g}"] = pedestrian_mesh(height, swing)
        self.entry = {name: k for k, name in enumerate(meshes)}
        side = int(np.ceil(len(meshes) ** (1 / 3)))
        lattice = np.stack(np.unravel_index(np.arange(len(meshes)), (side, side, side)), axis=1)
        self.offsets = (lattice - (side - 1) / 2) * ATLAS_SPACING
        parts = [
            mesh.transformed(np.eye(3), offset) for mesh, offset in zip(meshes.values(), self.offsets, strict=True)
        ]
        self.mesh = Mesh.concatenate(parts)
        self.radius = {name: float(np.linalg.norm(np.abs(m.vertices).max(axis=0))) for name, m in meshes.items()}
        self.scene = _scene(self.mesh)

    def entries_for(self, agent: Agent, speed: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """Atlas entry of `agent` at each sample: its shape, or for a pedestrian the gait pose of the moment."""
        if not agent.shape.startswith("pedestrian"):
            return np.full(len(speed), self.entry[agent.shape])
        swing = MAX_SWING * np.minimum(1.0, speed / 1.3) * np.sin(2 * np.pi * distance / STRIDE)
        pose = np.rint((swing + MAX_SWING) / (2 * MAX_SWING) * (GAIT_POSES - 1)).astype(np.int64)
        return self.entry[f"{agent.shape}/0"] + pose


@dataclass
class Sweep:
    """One scan: points (N,3) sensor frame at each point's own time, intensity (N,), labels (N,) uint32,
    times (N,) seconds in the sweep."""

    points: np.ndarray
    intensity: np.ndarray
    labels: np.ndarray
    times: np.ndarray


class SweepCaster:
    """Casts sweeps of one sensor in one static scene with a set of agents."""

    def __init__(
        self, sensor: Sensor, static_mesh: Mesh, agents: list[Agent], atlas: AgentAtlas, grid: StreetGrid | None = None
    ) -> None:
        self.sensor = sensor
        self.grid = grid
        self.asphalt = np.asarray(static_mesh.materials == MATERIAL_ID["asphalt"])
        self.static_scene = _scene(static_mesh)
        self.static_reflectivity = REFLECTIVITY[static_mesh.materials]
        self.atlas = atlas
        self.atlas_reflectivity = REFLECTIVITY[atlas.mesh.materials]
        self.agents = agents

    def cast(self, ego: Trajectory, sweep_start: float, scan_index: int, rng: np.random.Generator) -> Sweep:
        """Sweep `scan_index`, starting at `sweep_start` seconds, from the ego trajectory; `rng` draws noise
        and dropout."""
        sensor = self.sensor
        group_times, local_dirs = sensor.firing(scan_index, rng)
        beams = local_dirs.shape[1]
        pose = ego.sample(sweep_start + group_times)
        rotation = rotation_matrices(pose["yaw"], pose["pitch"], pose["roll"])
        origins = pose["position"]
        world_dirs = np.einsum("gij,gbj->gbi", rotation, local_dirs)
        ray_origins = np.repeat(origins, beams, axis=0)
        flat_dirs = world_dirs.reshape(-1, 3)

        t_hit, primitive, normal = _cast(self.static_scene, ray_origins, flat_dirs)
        static_hit = np.minimum(primitive, len(self.static_reflectivity) - 1)
        reflectivity = self.static_reflectivity[static_hit]
        if self.grid is not None:
            road = np.isfinite(t_hit) & self.asphalt[static_hit]
            where = ray_origins[road] + flat_dirs[road] * t_hit[road, None]
            reflectivity[np.nonzero(road)[0][self.grid.on_marking(where[:, 0], where[:, 1])]] = MARKING_REFLECTIVITY
        labels = np.full(len(t_hit), STATIC, dtype=np.uint32)
        centre = local_dirs.mean(axis=1)
        centre /= np.linalg.norm(centre, axis=1, keepdims=True)
        spread = np.arccos(np.clip(np.einsum("gbi,gi->gb", local_dirs, centre).min(axis=1), -1, 1))
        fan = (np.einsum("gij,gj->gi", rotation, centre), spread)
        self._cast_agents(sweep_start + group_times, origins, world_dirs, fan, t_hit, normal, reflectivity, labels)

        local = local_dirs.reshape(-1, 3)
        cos_incidence = np.abs(np.einsum("ij,ij->i", normal, flat_dirs))
        hit = np.isfinite(t_hit) & (t_hit >= sensor.min_range) & (t_hit <= sensor.max_range)
        signal = (
            reflectivity * np.maximum(cos_incidence, 0.05) * (0.5 * sensor.max_range / np.maximum(t_hit, 1e-3)) ** 2
        )
        keep_probability = (1 - sensor.dropout) * np.clip(signal / 0.05, 0, 1)
        keep = hit & (rng.random(len(t_hit)) < keep_probability)
        ranges = t_hit[keep] + rng.normal(0, sensor.range_noise, int(keep.sum()))
        intensity = np.clip(
            reflectivity[keep] * (0.3 + 0.7 * cos_incidence[keep]) + rng.normal(0, 0.02, len(ranges)), 0, 1
        )
        times = np.repeat(group_times, beams)[keep]
        return Sweep(
            (local[keep] * ranges[:, None]).astype(np.float32),
            intensity.astype(np.float32),
            labels[keep],
            times.astype(np.float32),
        )

    def _cast_agents(
        self,
        times: np.ndarray,
        origins: np.ndarray,
        world_dirs: np.ndarray,
        fan: tuple[np.ndarray, np.ndarray],
        t_hit: np.ndarray,
        normal: np.ndarray,
        reflectivity: np.ndarray,
        labels: np.ndarray,
    ) -> None:
        """Cast the rays that may meet an agent in the atlas and keep hits nearer than the static ones (in place).

        `fan` is each ray group's central world direction (G,3) and angular half-width (G,) radians: groups
        whose fan misses an agent's bounding cone are skipped before single rays are tested.
        """
        fan_centre, fan_spread = fan
        beams = world_dirs.shape[1]
        ray_ids, atlas_origins, atlas_dirs, bodies, agent_ids, moving = [], [], [], [], [], []
        for agent in self.agents:
            state = agent.trajectory.sample(times)
            radius = (
                self.atlas.radius[agent.shape if not agent.shape.startswith("pedestrian") else f"{agent.shape}/0"] + 0.3
            )
            centre = state["position"] + [0, 0, agent.height / 2]
            offset = centre - origins
            distance = np.linalg.norm(offset, axis=1)
            if distance.min() > self.sensor.max_range + radius:
                continue
            towards = offset / np.maximum(distance, 1e-6)[:, None]
            cone = np.arcsin(np.clip(radius / np.maximum(distance, 1e-6), 0, 1))
            cos_to_fan = np.einsum("gi,gi->g", fan_centre, towards)
            near_groups = np.nonzero(cos_to_fan >= np.cos(np.minimum(cone + fan_spread, np.pi)))[0]
            if not len(near_groups):
                continue
            inside = (
                np.einsum("gbi,gi->gb", world_dirs[near_groups], towards[near_groups])
                >= np.cos(cone[near_groups])[:, None]
            )
            hit_group, beam = np.nonzero(inside)
            if not len(hit_group):
                continue
            group = near_groups[hit_group]
            body = rotation_matrices(state["yaw"][group], state["pitch"][group], state["roll"][group])
            entry = self.atlas.entries_for(agent, state["speed"][group], state["distance"][group])
            local_origin = (
                np.einsum("kji,kj->ki", body, origins[group] - state["position"][group]) + self.atlas.offsets[entry]
            )
            local_dir = np.einsum("kji,kj->ki", body, world_dirs[group, beam])
            ray_ids.append(group * beams + beam)
            atlas_origins.append(local_origin)
            atlas_dirs.append(local_dir)
            bodies.append(body)
            agent_ids.append(np.full(len(group), agent.id))
            moving.append(state["speed"][group] > MOVING_SPEED)
        if not ray_ids:
            return
        ray_ids, agent_ids, moving = np.concatenate(ray_ids), np.concatenate(agent_ids), np.concatenate(moving)
        agent_t, primitive, agent_normal = _cast(
            self.atlas.scene, np.concatenate(atlas_origins), np.concatenate(atlas_dirs)
        )
        nearer = (agent_t <= self.sensor.max_range) & ~(agent_t >= t_hit[ray_ids])
        order = np.lexsort((agent_t[nearer], ray_ids[nearer]))
        candidates = np.nonzero(nearer)[0][order]
        first = candidates[np.unique(ray_ids[candidates], return_index=True)[1]]
        rays = ray_ids[first]
        t_hit[rays] = agent_t[first]
        normal[rays] = np.einsum("kij,kj->ki", np.concatenate(bodies)[first], agent_normal[first])
        reflectivity[rays] = self.atlas_reflectivity[primitive[first]]
        classes = np.array([[a.static_class, a.moving_class] for a in self.agents], dtype=np.uint32)
        agent = agent_ids[first]
        labels[rays] = classes[agent, moving[first].astype(np.int64)] | ((agent.astype(np.uint32) + 1) << 16)
