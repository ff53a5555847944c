"""Casting one sweep: every ray leaves the sensor pose of its own firing time, agents stand where they are then.

Three Open3D RaycastingScenes do the work, each hit by one `cast_rays` call a scan:
- the static scene (built once a drive) gets all rays of the sweep in world coordinates, each from its
  own laser (lasers sit at their own heights in the sensor head);
- the agent atlas holds every agent shape (and each pedestrian gait pose) once, far apart; each ray
  that may meet an agent is moved into that agent's body frame at the ray's own time (and onto the
  atlas entry of its gait pose), so agent motion within the sweep is exact per ray, not sliced.
- the carrier car's body, in the sensor frame, blocks the steepest rays and returns some as static points.
The nearest hit wins; `mapping.simulation.optics` turns hits into returns (speckle, glass, dropout, noise,
mixed pixels, intensity), losing returns in runs along each ring. Hits from the atlas farther than the sensor's
range are ignored, which is why atlas entries sit further apart than any range.
"""

from dataclasses import dataclass

import numpy as np

from mapping.io.semantic_kitti import STATIC_LABEL
from mapping.simulation import optics
from mapping.simulation.agents import MOVING_SPEED, Agent
from mapping.simulation.geometry import rotation_matrices
from mapping.simulation.meshes import MATERIAL_ID, Mesh
from mapping.simulation.people import (
    GAIT_POSES,
    MAX_SWING,
    STRIDE,
    CyclistBody,
    PersonBody,
    cyclist_mesh,
    pedestrian_mesh,
)
from mapping.simulation.sensors import Calibration, Sensor
from mapping.simulation.shapes import ego_body_mesh
from mapping.simulation.streets import StreetNetwork
from mapping.simulation.trajectory import Trajectory
from mapping.simulation.vehicles import vehicle_mesh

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
    """Every agent's body once (a pedestrian once per gait pose), in its own frame, on a lattice `ATLAS_SPACING`
    metres apart, in one scene. `first[agent.id]` is the agent's first entry, `radius[agent.id]` the radius
    (metres) of the sphere about its origin that holds it."""

    def __init__(self, agents: list[Agent]) -> None:
        swings = np.linspace(-MAX_SWING, MAX_SWING, GAIT_POSES)
        meshes, self.first, self.radius = [], {}, {}
        for agent in agents:
            self.first[agent.id] = len(meshes)
            if isinstance(agent.body, PersonBody):
                meshes += [pedestrian_mesh(agent.body, swing) for swing in swings]
            elif isinstance(agent.body, CyclistBody):
                meshes.append(cyclist_mesh(agent.body))
            else:
                meshes.append(vehicle_mesh(agent.body))
            self.radius[agent.id] = float(np.linalg.norm(np.abs(meshes[-1].vertices).max(axis=0)))
        side = max(1, int(np.ceil(len(meshes) ** (1 / 3) - 1e-9)))
        lattice = np.stack(np.unravel_index(np.arange(len(meshes)), (side, side, side)), axis=1)
        self.offsets = (lattice - (side - 1) / 2) * ATLAS_SPACING
        parts = [mesh.transformed(np.eye(3), offset) for mesh, offset in zip(meshes, self.offsets, strict=True)]
        self.mesh = Mesh.concatenate(parts)
        self.scene = _scene(self.mesh) if len(self.mesh.triangles) else None

    def entries_for(self, agent: Agent, speed: np.ndarray, distance: np.ndarray) -> np.ndarray:
        """Atlas entry of `agent` at each sample: its body, or for a pedestrian the gait pose of the moment."""
        if not isinstance(agent.body, PersonBody):
            return np.full(len(speed), self.first[agent.id])
        swing = MAX_SWING * np.minimum(1.0, speed / 1.3) * np.sin(2 * np.pi * distance / STRIDE)
        pose = np.rint((swing + MAX_SWING) / (2 * MAX_SWING) * (GAIT_POSES - 1)).astype(np.int64)
        return self.first[agent.id] + pose


@dataclass
class Sweep:
    """One scan: points (N,3) sensor frame at each point's own time, intensity (N,), labels (N,) uint32,
    times (N,) seconds in the sweep."""

    points: np.ndarray
    intensity: np.ndarray
    labels: np.ndarray
    times: np.ndarray


class SweepCaster:
    """Casts sweeps of one unit (`calibration`) of one sensor in one static scene with a set of agents."""

    def __init__(
        self,
        sensor: Sensor,
        static_mesh: Mesh,
        agents: list[Agent],
        atlas: AgentAtlas,
        network: StreetNetwork | None = None,
        calibration: Calibration | None = None,
    ) -> None:
        self.sensor = sensor
        self.calibration = calibration
        self.network = network
        self.static_materials = np.asarray(static_mesh.materials)
        self.static_scene = _scene(static_mesh)
        self.atlas = atlas
        self.agents = agents
        body = ego_body_mesh(sensor)
        self.ego_scene = _scene(body)
        self.ego_materials = np.asarray(body.materials)

    def cast(self, ego: Trajectory, sweep_start: float, scan_index: int, rng: np.random.Generator) -> Sweep:
        """Sweep `scan_index`, starting at `sweep_start` seconds, from the ego trajectory; `rng` draws jitter,
        noise, speckle and dropout. Points come ring by ring (laser by laser, each in firing order), as
        spinning LiDARs write them."""
        sensor = self.sensor
        group_times, local_dirs = sensor.firing(scan_index, rng, self.calibration)
        groups, beams = local_dirs.shape[:2]
        emitters = np.broadcast_to(sensor.emitters(), local_dirs.shape)
        pose = ego.sample(sweep_start + group_times)
        rotation = rotation_matrices(pose["yaw"], pose["pitch"], pose["roll"])
        origins = pose["position"]
        world_dirs = np.einsum("gij,gbj->gbi", rotation, local_dirs)
        world_origins = origins[:, None, :] + np.einsum("gij,gbj->gbi", rotation, emitters)
        ray_origins = world_origins.reshape(-1, 3)
        flat_dirs = world_dirs.reshape(-1, 3)

        t_hit, primitive, normal = _cast(self.static_scene, ray_origins, flat_dirs)
        material = self.static_materials[np.minimum(primitive, len(self.static_materials) - 1)]
        if self.network is not None:
            road = np.isfinite(t_hit) & (material == MATERIAL_ID["asphalt"])
            where = ray_origins[road] + flat_dirs[road] * t_hit[road, None]
            material[np.nonzero(road)[0][self.network.on_marking(where[:, 0], where[:, 1])]] = MATERIAL_ID["marking"]
        labels = np.full(len(t_hit), STATIC_LABEL, dtype=np.uint32)
        centre = local_dirs.mean(axis=1)
        centre /= np.linalg.norm(centre, axis=1, keepdims=True)
        spread = np.arccos(np.clip(np.einsum("gbi,gi->gb", local_dirs, centre).min(axis=1), -1, 1))
        fan = (np.einsum("gij,gj->gi", rotation, centre), spread)
        near_agent = self._cast_agents(
            sweep_start + group_times, origins, world_origins, world_dirs, fan, t_hit, normal, material, labels
        )
        local = local_dirs.reshape(-1, 3)
        self._cast_ego_body(emitters.reshape(-1, 3), local, rotation, t_hit, normal, material, labels)

        cos_incidence = np.abs(np.einsum("ij,ij->i", normal, flat_dirs))
        t_hit, passes = optics.penetrate(t_hit, material, rng, optics.ring_uniform((groups, beams), rng).reshape(-1))
        mixable = ((labels == STATIC_LABEL) & ~near_agent).reshape(groups, beams)
        t_hit = optics.mix_edges(t_hit.reshape(groups, beams), mixable[:-1] & mixable[1:], rng).reshape(-1)
        hit = np.isfinite(t_hit) & (t_hit >= sensor.min_range) & (t_hit <= sensor.max_range) & ~passes
        chance = optics.ring_uniform((groups, beams), rng).reshape(-1)
        keep = hit & (chance < optics.keep_probability(sensor, t_hit, material, cos_incidence))
        keep = np.nonzero(keep.reshape(groups, beams).T.reshape(-1))[0]
        keep = (keep % groups) * beams + keep // groups
        ranges = t_hit[keep] + optics.range_noise(sensor, t_hit[keep], cos_incidence[keep], rng)
        values = optics.intensity(sensor, t_hit[keep], material[keep], cos_incidence[keep], rng)
        points = emitters.reshape(-1, 3)[keep] + local[keep] * ranges[:, None]
        times = np.repeat(group_times, beams)[keep]
        distance = np.linalg.norm(points, axis=1)
        inside = (distance >= sensor.min_range) & (distance <= sensor.max_range)  # noise never leaves the range
        return Sweep(
            points[inside].astype(np.float32),
            values[inside].astype(np.float32),
            labels[keep][inside],
            times[inside].astype(np.float32),
        )

    def _cast_ego_body(
        self,
        emitters: np.ndarray,
        local_dirs: np.ndarray,
        rotation: np.ndarray,
        t_hit: np.ndarray,
        normal: np.ndarray,
        material: np.ndarray,
        labels: np.ndarray,
    ) -> None:
        """Rays (R,) from the lasers `emitters` (R,3) along `local_dirs` (R,3), sensor frame, that meet the carrier
        car first: its body blocks them and returns them as static points (labels 9, in place). `rotation` (G,3,3)
        turns the body normals into the world frame, as the other normals are."""
        down = np.nonzero(local_dirs[:, 2] < 0)[0]
        ego_t, primitive, ego_normal = _cast(self.ego_scene, emitters[down], local_dirs[down])
        first = np.isfinite(ego_t) & ~(ego_t >= t_hit[down])
        rays = down[first]
        t_hit[rays] = ego_t[first]
        beams = len(t_hit) // len(rotation)
        normal[rays] = np.einsum("kij,kj->ki", rotation[rays // beams], ego_normal[first])
        material[rays] = self.ego_materials[primitive[first]]
        labels[rays] = STATIC_LABEL

    def _cast_agents(
        self,
        times: np.ndarray,
        origins: np.ndarray,
        ray_origins: np.ndarray,
        world_dirs: np.ndarray,
        fan: tuple[np.ndarray, np.ndarray],
        t_hit: np.ndarray,
        normal: np.ndarray,
        material: np.ndarray,
        labels: np.ndarray,
    ) -> np.ndarray:
        """Cast the rays that may meet an agent in the atlas and keep hits nearer than the static ones (in place).
        Returns a mask (R,) of the rays that passed within an agent's bounding sphere (their edges stay unmixed:
        a mixed pixel there would float inside the agent's box with a static label).

        `origins` (G,3) is the sensor's position at each group's time, `ray_origins` (G,B,3) each laser's.

        `fan` is each ray group's central world direction (G,3) and angular half-width (G,) radians: groups
        whose fan misses an agent's bounding cone are skipped before single rays are tested.
        """
        fan_centre, fan_spread = fan
        beams = world_dirs.shape[1]
        ray_ids, atlas_origins, atlas_dirs, bodies, agent_ids, moving = [], [], [], [], [], []
        for agent in self.agents:
            state = agent.trajectory.sample(times)
            radius = self.atlas.radius[agent.id] + 0.3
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
                np.einsum("kji,kj->ki", body, ray_origins[group, beam] - state["position"][group])
                + self.atlas.offsets[entry]
            )
            local_dir = np.einsum("kji,kj->ki", body, world_dirs[group, beam])
            ray_ids.append(group * beams + beam)
            atlas_origins.append(local_origin)
            atlas_dirs.append(local_dir)
            bodies.append(body)
            agent_ids.append(np.full(len(group), agent.id))
            moving.append(state["speed"][group] > MOVING_SPEED)
        near_agent = np.zeros(len(t_hit), dtype=bool)
        if not ray_ids:
            return near_agent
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
        material[rays] = self.atlas.mesh.materials[primitive[first]]
        classes = np.array([[a.static_class, a.moving_class] for a in self.agents], dtype=np.uint32)
        agent = agent_ids[first]
        labels[rays] = classes[agent, moving[first].astype(np.int64)] | ((agent.astype(np.uint32) + 1) << 16)
        near_agent[ray_ids] = True
        return near_agent
