"""A whole synthetic drive written as a SemanticKITTI sequence, with its ground truth.

`simulate(out, sensor, scans, seed)` writes under `out/sequences/00/`:
    velodyne/NNNNNN.bin      float32 x y z intensity in the LiDAR frame at each point's firing time (not deskewed)
    labels/NNNNNN.label      uint32: 9 static world; agents get their moving class (252 car, 253 bicyclist,
                             254 person, 258 truck/van, 259 other vehicle/bus) while moving at that instant
                             (> 0.1 m/s), their resting class (10, 31, 30, 18, 20) otherwise; agent instance
                             id (agent id + 1) in the upper 16 bits
    timestamps/NNNNNN.npy    float32 (N,) seconds of each point since the start of its sweep, in [0, period)
    poses.txt                KITTI camera-frame poses; with calib.txt's Tr they give the LiDAR pose
                             (world <- LiDAR) at the END of each sweep, KISS-ICP's deskew reference
    calib.txt                KITTI's P0-P3 and its (non-identity) Tr
    times.txt                the time of each pose: end of sweep k = (k + 1) * period seconds
    static_mesh.ply          everything that never moves (parked cars included), world frame
    agents.json              sensor, layout, agents, classes, boxes and trajectories (samples every 0.05 s, to be
                             interpolated linearly: pose = Rz(yaw) Ry(pitch) Rx(roll), position = ground
                             point under the box centre)
and `out/poses/00.txt` (a copy of poses.txt where kiss-icp's KITTI loader looks for it).
The world frame is the LiDAR frame of pose 0. The street layout is the seed's (`draw_layout`) unless given.
Same seed, same bytes.
"""

import contextlib
import json
import os
import shutil
import subprocess
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from mapping.io.mesh_io import mesh_from_arrays, save_mesh
from mapping.io.semantic_kitti import write_calib, write_sequence_poses, write_sequence_scan, write_times
from mapping.simulation.agents import MOVING_SPEED, SAMPLE_DT, Agent, EgoMotion
from mapping.simulation.geometry import poses_from
from mapping.simulation.layouts import LAYOUTS, Layout, generate_layout
from mapping.simulation.meshes import Mesh
from mapping.simulation.raycast import AgentAtlas, SweepCaster
from mapping.simulation.routes import Route, junctions_along, plan_route
from mapping.simulation.sensors import SENSORS, Sensor
from mapping.simulation.static_scene import NEAR_ROUTE, StaticSceneBuilder
from mapping.simulation.streets import StreetNetwork
from mapping.simulation.terrain import Terrain
from mapping.simulation.traffic import AgentFactory
from mapping.simulation.trajectory import SpeedPlan, Stop, Trajectory, plan_motion
from mosmap_common import atomic_path, write_text_atomic

# KITTI odometry sequence 00's calibration (LiDAR -> left camera, and the camera projections).
KITTI_TR = np.array(
    [
        [4.276802385584e-04, -9.999672484946e-01, -8.084491683471e-03, -1.198459927713e-02],
        [-7.210626507497e-03, 8.081198471645e-03, -9.999413164504e-01, -5.403984729748e-02],
        [9.999738645903e-01, 4.859485810390e-04, -7.206933692422e-03, -2.921968648686e-01],
        [0.0, 0.0, 0.0, 1.0],
    ]
)
KITTI_P0 = np.array([[718.856, 0.0, 607.1928, 0.0], [0.0, 718.856, 185.2157, 0.0], [0.0, 0.0, 1.0, 0.0]])
EGO_BACKWARD = 80.0  # metres of ego path behind the origin (room for followers)
EGO_FREE_FROM = EGO_BACKWARD + 45.0  # metres of ego path before its first turn, stop or speed change
EGO_DT = 0.01
BUSY = (0.4, 2.0)  # range of a drive's traffic level (1: the expected numbers of agents) in light-traffic layouts
QUIET = (0.12, 0.1)  # share of those drives on nearly empty streets, and their highest traffic level


@dataclass
class World:
    """Everything one drive needs: the layout, the ego's trajectory, the static scene, the agents."""

    sensor: Sensor
    scans: int
    layout: str
    network: StreetNetwork
    terrain: Terrain
    ego: Trajectory
    static_mesh: Mesh
    agents: list[Agent]


def route_length(duration: float) -> float:
    """Metres of ego route planned for a drive of `duration` seconds (more than it can drive)."""
    return EGO_BACKWARD + 14.0 * (duration + 12.0) + 100.0


def place_ego(layout: Layout, rng: np.random.Generator, duration: float) -> Route:
    """The ego's route through `layout`, in the world frame: the layout is moved so that the ego's lane is at the
    origin, heading +x, `EGO_BACKWARD` metres along the route (where the first sweep ends)."""
    network = StreetNetwork(layout.streets)
    start = layout.ego_s - EGO_BACKWARD
    route = plan_route(
        network, rng, layout.ego_street, start, 1, route_length(duration), layout.turn_probability, EGO_FREE_FROM
    )
    x, y, heading = route.path(lambda street: street.lane_offset(layout.ego_lane)).at(EGO_BACKWARD)
    c, s = np.cos(-heading), np.sin(-heading)
    moved = network.transformed(-float(heading), -np.array([[c, -s], [s, c]]) @ np.array([x, y]))
    return Route(moved, route.legs)


def ego_motion(
    rng: np.random.Generator, route: Route, lane: int, duration: float, period: float, dense: bool = False
) -> EgoMotion:
    """The ego's lane path along `route` and its arc length over time: constant speed through the origin at the
    end of sweep 0, then speed changes, slow-downs in turns and stops before some junctions (more and longer in
    `dense` traffic)."""
    start_speed = float(rng.uniform(6.0, 10.0))
    path = route.path(lambda street: street.lane_offset(lane))
    cruise = np.full(len(path.s), start_speed)
    position = EGO_FREE_FROM
    while position < path.length:
        span = rng.uniform(40, 120)
        cruise[(path.s >= position) & (path.s < position + span)] = rng.uniform(4.0 if dense else 6.0, 13.9)
        position += span
    candidates = [
        s_junction - 14.0
        for _, s_junction, _ in junctions_along(path, route.network)
        if s_junction - 14.0 > EGO_FREE_FROM
    ]
    chosen = [s_stop for s_stop in candidates if rng.random() < (0.6 if dense else 0.4)]
    reachable = [s_stop for s_stop in candidates if s_stop < EGO_FREE_FROM + 6.0 * duration]
    if reachable and not any(s_stop < EGO_FREE_FROM + 6.0 * duration for s_stop in chosen):
        chosen.append(reachable[0])
    dwell = (2.0, 8.0) if dense else (1.0, 4.0)
    stops = [Stop(s_stop, float(rng.uniform(*dwell))) for s_stop in sorted(chosen)]
    times = np.arange(0.0, duration + 10.0, EGO_DT)
    s, _ = plan_motion(
        path,
        SpeedPlan(cruise, accel=1.5, decel=2.5, start_speed=start_speed, stops=tuple(stops)),
        times,
        EGO_BACKWARD - start_speed * period,
    )
    return EgoMotion(times, s, start_speed, path, route, lane)


def _traffic_level(rng: np.random.Generator) -> float:
    """A light-traffic drive's traffic level: nearly empty streets (`QUIET`) or anything up to busy ones."""
    share, highest = QUIET
    return float(rng.uniform(0.0, highest) if rng.random() < share else rng.uniform(*BUSY))


def _ego_trajectory(motion: EgoMotion, terrain: Terrain, mount_height: float) -> Trajectory:
    x, y, heading = motion.path.at(motion.s)
    pitch, roll = terrain.slope_angles(x, y, heading, 1.4)
    position = np.stack([x, y, terrain.hills(x, y) + mount_height], axis=1)
    speed = np.gradient(motion.s, motion.times)
    return Trajectory(0.0, EGO_DT, position, heading, pitch, roll, speed, motion.s - motion.s[0])


def draw_layout(seed: int) -> str:
    """The layout a seed's drive takes place in (one of LAYOUTS)."""
    return str(LAYOUTS[np.random.default_rng(np.random.SeedSequence([seed, 3])).integers(len(LAYOUTS))])


def build_world(sensor: Sensor, scans: int, seed: int, layout: str | None = None) -> World:
    """Generate the street scene, the ego drive and the agents for `scans` sweeps of `sensor`, in `layout` (one of
    LAYOUTS; default: the seed's, `draw_layout`)."""
    layout_rng, agent_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    duration = scans * sensor.period
    name = layout or draw_layout(seed)
    plan = generate_layout(layout_rng, name, route_length(duration) + 200.0)
    route = place_ego(plan, layout_rng, duration)
    motion = ego_motion(layout_rng, route, plan.ego_lane, duration, sensor.period, plan.dense)
    network = route.network
    terrain = Terrain.generate(layout_rng, network, -sensor.mount_height)
    driven = motion.path.s <= float(np.interp(duration + 1.0, motion.times, motion.s)) + 40.0
    route_xy = motion.path.xy[driven & (motion.path.s >= EGO_BACKWARD - 40.0)]
    low, high = route_xy.min(axis=0) - NEAR_ROUTE, route_xy.max(axis=0) + NEAR_ROUTE
    scene = StaticSceneBuilder(layout_rng, network, terrain, route_xy).build((low[0], high[0], low[1], high[1]))
    busy = 1.0 if plan.dense else _traffic_level(agent_rng)
    factory = AgentFactory(agent_rng, network, terrain, motion, duration, plan.dense, busy)
    factory.add_ego_lane_companions()
    factory.add_oncoming(busy * (1 + duration / 4) * (2 if plan.dense else 1))
    if plan.dense:
        factory.add_lane_queues(1 + int(duration / 15))
    factory.add_cross_traffic(busy * 1.5)
    factory.add_cyclists(busy * (0.5 + duration / 10))
    factory.add_parking_manoeuvres(scene.free_spots, busy * (0.7 + duration / 20))
    factory.add_pedestrians(busy * (1 + duration / 4), busy * 1.2)
    ego = _ego_trajectory(motion, terrain, sensor.mount_height)
    return World(sensor, scans, name, network, terrain, ego, scene.mesh, factory.agents)


def _agents_document(world: World, seed: int) -> dict:
    sensor = asdict(world.sensor)
    return {
        "format": FORMAT,
        "seed": seed,
        "sensor": sensor,
        "scans": world.scans,
        "scan_period": world.sensor.period,
        "layout": world.layout,
        "simulator": simulator_version(),
        "frame": (
            "world = LiDAR frame of pose 0; "
            "agent pose = Rz(yaw) Ry(pitch) Rx(roll) about the ground point under the box centre"
        ),
        "sample_dt": SAMPLE_DT,
        "moving_speed": MOVING_SPEED,
        "agents": [agent.to_json() for agent in world.agents],
    }


SCAN_FOLDERS = {"velodyne": ".bin", "labels": ".label", "timestamps": ".npy"}


FORMAT = "mosmap synthetic drive 1"


def simulator_version() -> str:
    """What simulated a drive: mosmap's version and, in a git checkout, its commit (`+g<sha>`, `-dirty` when
    it has local changes), so provenance can name the code that regenerates the drive."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        name = f"mosmap {version('mosmap')}"
    except PackageNotFoundError:
        name = "mosmap"
    here = Path(__file__).parent
    try:
        sha = subprocess.run(
            ["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True
        )
        dirty = subprocess.run(
            ["git", "-C", str(here), "status", "--porcelain", "--", "."], capture_output=True, text=True
        )
    except OSError:
        return name
    if sha.returncode != 0:
        return name
    return f"{name}+g{sha.stdout.strip()}{'-dirty' if dirty.stdout.strip() else ''}"


def _is_simulated(folder: Path) -> bool:
    try:
        return json.loads((folder / "agents.json").read_text()).get("format") == FORMAT
    except (OSError, ValueError, AttributeError):
        return False


def _check_target(folder: Path, overwrite: bool) -> None:
    """Never mix two drives in one folder: an earlier simulated drive is replaced, any other sequence
    (real data, say) is refused unless `overwrite`."""
    old = _scan_files(folder)
    if old and not (overwrite or _is_simulated(folder)):
        scans = sum(p.parent.name == "velodyne" for p in old)
        raise FileExistsError(
            f"{folder} already holds a sequence that simulate did not write ({scans} scans); choose another folder"
        )


def _scan_files(folder: Path) -> list[Path]:
    return [
        p for sub, suffix in SCAN_FOLDERS.items() if (folder / sub).is_dir() for p in (folder / sub).glob(f"*{suffix}")
    ]


def _move_into(staging: Path, folder: Path) -> None:
    """Replace the drive in `folder` with the finished one in `staging`: the old scans go only now, so a
    crash while simulating leaves the earlier drive whole."""
    for path in _scan_files(folder):
        path.unlink()
    for path in sorted(staging.rglob("*")):
        if path.is_file():
            target = folder / path.relative_to(staging)
            target.parent.mkdir(parents=True, exist_ok=True)
            os.replace(path, target)


def simulate(
    out: str | os.PathLike,
    sensor: str = "hdl64",
    scans: int = 100,
    seed: int = 0,
    progress: Callable[[int, int], None] | None = None,
    overwrite: bool = False,
    layout: str | None = None,
) -> Path:
    """Simulate a labelled drive into the SemanticKITTI root `out` (in `layout`, default the seed's); returns the
    sequence folder.

    Bad arguments raise ValueError before anything is written (`check_arguments`); a failure while
    simulating leaves no folder behind that it created.
    """
    check_arguments(out, sensor, scans, seed, overwrite, layout)
    out = Path(out)
    model = SENSORS[sensor]
    folder = out / "sequences" / "00"
    with _removed_on_failure(out, folder.parent, folder, out / "poses"):
        folder.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=".00.partial-", dir=folder.parent))
        try:
            _write_drive(staging, model, scans, seed, progress, layout)
            _move_into(staging, folder)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        write_text_atomic(out / "poses" / "00.txt", (folder / "poses.txt").read_text())
    return folder


def check_arguments(
    out: str | os.PathLike, sensor: str, scans: int, seed: int, overwrite: bool = False, layout: str | None = None
) -> None:
    """ValueError with a one-line reason for arguments `simulate` cannot use: an unknown sensor or layout,
    scans < 1, a negative seed (numpy's seeds are non-negative), an `out` that is, or lies under, a file, is a
    sequence folder itself, cannot be written, or whose sequences/00 or poses/00.txt is of the wrong kind; and
    FileExistsError where `out` holds a sequence simulate did not write and `overwrite` is off."""
    if sensor not in SENSORS:
        raise ValueError(f"unknown sensor {sensor!r}; choose one of {', '.join(SENSORS)}")
    if layout is not None and layout not in LAYOUTS:
        raise ValueError(f"unknown layout {layout!r}; choose one of {', '.join(LAYOUTS)}")
    if scans < 1:
        raise ValueError(f"scans must be at least 1, got {scans}")
    if seed < 0:
        raise ValueError(f"seed must be 0 or more, got {seed}")
    out = Path(out)
    existing = next(p for p in (out, *out.parents) if p.exists())
    if not existing.is_dir():
        raise ValueError(f"{out}: " + ("a file" if existing == out else f"{existing} is a file") + ", not a folder")
    if (out / "velodyne").is_dir():
        raise ValueError(f"{out}: a sequence folder (it has velodyne/); give the root that sequences/00 goes under")
    for folder in (out / "sequences", out / "sequences" / "00", out / "poses"):
        if folder.exists() and not folder.is_dir():
            raise ValueError(f"{folder}: a file, not a folder")
    if (out / "poses" / "00.txt").is_dir():
        raise ValueError(f"{out / 'poses' / '00.txt'}: a folder, not a file")
    if not os.access(existing, os.W_OK):
        raise ValueError(f"{out}: cannot write under {existing}")
    _check_target(out / "sequences" / "00", overwrite)


@contextlib.contextmanager
def _removed_on_failure(out: Path, *inside: Path) -> Iterator[None]:
    """If the block raises, remove the folders that did not exist before it (`out`, any missing parents of
    it, the `inside` folders) and are empty by then: a failed run leaves the tree as it found it."""
    new = [p for p in reversed((out, *out.parents)) if not p.exists()] + [p for p in inside if not p.exists()]
    try:
        yield
    except BaseException:
        for folder in reversed(new):
            with contextlib.suppress(OSError):
                folder.rmdir()
        raise


def _write_drive(
    folder: Path,
    model: Sensor,
    scans: int,
    seed: int,
    progress: Callable[[int, int], None] | None,
    layout: str | None,
) -> None:
    """Simulate and write every file of the sequence folder."""
    world = build_world(model, scans, seed, layout)
    calibration = model.calibrate(np.random.default_rng(np.random.SeedSequence([seed, 2])))
    caster = SweepCaster(model, world.static_mesh, world.agents, AgentAtlas(world.agents), world.network, calibration)
    noise_seeds = np.random.SeedSequence([seed, 1]).spawn(scans)
    for k in range(scans):
        sweep = caster.cast(world.ego, k * model.period, k, np.random.default_rng(noise_seeds[k]))
        write_sequence_scan(folder, k, np.column_stack([sweep.points, sweep.intensity]), sweep.labels)
        with atomic_path(folder / "timestamps" / f"{k:06d}.npy") as tmp:
            np.save(tmp, sweep.times)
        if progress is not None:
            progress(k + 1, scans)
    pose_times = (np.arange(scans) + 1) * model.period
    state = world.ego.sample(pose_times)
    lidar_poses = poses_from(state["position"], state["yaw"], state["pitch"], state["roll"])
    write_calib(folder / "calib.txt", {"P0": KITTI_P0, "P1": KITTI_P0, "P2": KITTI_P0, "P3": KITTI_P0, "Tr": KITTI_TR})
    write_sequence_poses(folder, lidar_poses, KITTI_TR)
    write_times(folder / "times.txt", pose_times)
    save_mesh(mesh_from_arrays(world.static_mesh.vertices, world.static_mesh.triangles), folder / "static_mesh.ply")
    write_text_atomic(folder / "agents.json", json.dumps(_agents_document(world, seed)))
