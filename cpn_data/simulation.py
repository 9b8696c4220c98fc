"""A small World/Body wrapper over PyBullet (DIRECT mode): table, tray, objects, stepping, settling.

PyBullet's integer ids stay inside this module. Poses are 4x4 transforms
``T_world_body`` (object frame to world, metres); PyBullet itself tracks a
body's centre of mass, which :class:`Body` hides. World frame: z up, table top
at z = 0. The tray is built in code from static boxes: four walls leaning
outwards around a square floor that is the table top itself.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from cpn_data.bullet import pybullet
from cpn_data.geometry import invert_transform, make_transform, matrix_to_quat, quat_to_matrix, random_rotation

TABLE_SIZE = 1.5  # side of the square table (m); larger than the tray and every camera footprint
TABLE_THICKNESS = 0.05  # m; the table is a static box whose top face is z = 0
TABLE_RGBA = (0.82, 0.78, 0.70, 1.0)
TRAY_RGBA = (0.45, 0.55, 0.65, 1.0)


@dataclass(frozen=True)
class Tray:
    """A square tray: floor (the table top) of side ``size`` centred at ``centre`` (x, y), walls ``depth`` high.

    Each wall leans outwards, ``wall_angle`` degrees from the floor (90 = upright), and is
    ``thickness`` thick; its inner face rises from the floor's edge.
    """

    centre: tuple[float, float]
    size: float = 0.384
    depth: float = 0.1
    wall_angle: float = 70.0
    thickness: float = 0.01

    def walls(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """The four walls as boxes: [(T_world_wall (4, 4), half_extents (3,)), ...].

        Box frame: x along the wall, y along the inward face normal, z up the slope.
        """
        a = np.deg2rad(self.wall_angle)
        slant = self.depth / np.sin(a)  # length of the inner face up the slope
        run = self.depth / np.tan(a)  # how far the top edge leans out past the floor edge
        length = self.size + 2 * (run + self.thickness / np.sin(a))  # reaches the neighbours' outer faces
        half = np.array([length / 2, self.thickness / 2, slant / 2])
        cx, cy = self.centre
        out = []
        for k in range(4):  # walls at -y, +x, +y, -x of the floor, turned by k * 90 deg about z
            yaw = np.pi / 2 * k
            Rz = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            # the wall at -y, then turned: its inner face rises from the floor edge y = -size / 2
            up = np.array([0.0, -np.cos(a), np.sin(a)])  # up the slope, outwards
            normal = np.array([0.0, np.sin(a), np.cos(a)])  # inner face normal, into the tray
            inner_mid = np.array([0.0, -self.size / 2, 0.0]) + up * slant / 2
            centre = inner_mid - normal * self.thickness / 2
            R = np.stack([np.array([1.0, 0.0, 0.0]), normal, up], axis=1)
            T = make_transform(Rz @ R, Rz @ centre + np.array([cx, cy, 0.0]))
            out.append((T, half))
        return out


@dataclass
class SettleResult:
    at_rest: bool  # every dynamic body moved slower than the thresholds at the last check
    exploded: bool  # a body went faster than the explosion speed, or its state became non-finite
    steps: int  # simulation steps taken
    max_speed: float  # fastest linear speed (m/s) at the last check
    removed: list = field(default_factory=list)  # names of bodies removed for leaving the ``keep`` box


class Body:
    """One rigid body. ``T_body_com`` is the centre-of-mass frame in the body (object) frame; ``scale`` the
    uniform scale its collision parts were loaded at (for an :class:`ObjectShape`: its mesh's scale against
    the object's own mesh)."""

    def __init__(self, world: "World", uid: int, name: str, T_body_com: np.ndarray, static: bool,
                 scale: float = 1.0):
        self.world, self.uid, self.name, self.static, self.scale = world, uid, name, static, scale
        self.T_body_com = T_body_com
        self.T_com_body = invert_transform(T_body_com)

    def pose(self) -> np.ndarray:
        """(4, 4) float64 T_world_body."""
        pos, quat = pybullet.getBasePositionAndOrientation(self.uid, physicsClientId=self.world.client)
        return make_transform(quat_to_matrix(np.asarray(quat)), np.asarray(pos)) @ self.T_com_body

    def set_pose(self, T_world_body: np.ndarray) -> None:
        T_world_com = np.asarray(T_world_body) @ self.T_body_com
        pybullet.resetBasePositionAndOrientation(self.uid, T_world_com[:3, 3], matrix_to_quat(T_world_com[:3, :3]),
                                                 physicsClientId=self.world.client)
        pybullet.resetBaseVelocity(self.uid, [0, 0, 0], [0, 0, 0], physicsClientId=self.world.client)

    def centre_of_mass(self) -> np.ndarray:
        """(3,) world position (m) of the centre of mass."""
        pos, _ = pybullet.getBasePositionAndOrientation(self.uid, physicsClientId=self.world.client)
        return np.asarray(pos)

    def velocity(self) -> tuple[np.ndarray, np.ndarray]:
        """Linear (m/s) and angular (rad/s) velocity, world frame, (3,) each."""
        lin, ang = pybullet.getBaseVelocity(self.uid, physicsClientId=self.world.client)
        return np.asarray(lin), np.asarray(ang)

    def set_velocity(self, linear, angular=(0.0, 0.0, 0.0)) -> None:
        pybullet.resetBaseVelocity(self.uid, list(linear), list(angular), physicsClientId=self.world.client)

    def set_friction(self, friction: float) -> None:
        pybullet.changeDynamics(self.uid, -1, lateralFriction=friction, physicsClientId=self.world.client)

    def aabb(self) -> np.ndarray:
        """(2, 3) world-frame axis-aligned bounds of the collision shape."""
        lo, hi = pybullet.getAABB(self.uid, physicsClientId=self.world.client)
        return np.array([lo, hi])


class World:
    """A PyBullet DIRECT client with gravity. Use as a context manager, or call :meth:`close`."""

    def __init__(self, time_step: float = 1.0 / 240.0, gravity: float = 9.81):
        self.client = pybullet.connect(pybullet.DIRECT)
        self.time_step = time_step
        pybullet.setGravity(0.0, 0.0, -gravity, physicsClientId=self.client)
        pybullet.setTimeStep(time_step, physicsClientId=self.client)
        self.bodies: list[Body] = []  # dynamic bodies, in the order they were added
        self.static: list[Body] = []
        self.tray: Tray | None = None
        self.table: Body | None = None
        self.robots: dict[str, int] = {}  # URDF bodies with joints (cpn_eval.panda), by name

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self.client is not None and pybullet.isConnected(self.client):
            pybullet.disconnect(self.client)
        self.client = None

    # ------------------------------------------------------------------ building

    def add_box(self, name: str, T_world_box: np.ndarray, half_extents, rgba=TRAY_RGBA,
                mass: float = 0.0, friction: float = 0.5) -> Body:
        """A box (static when mass is 0); the body frame is the box centre."""
        col = pybullet.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half_extents),
                                            physicsClientId=self.client)
        vis = pybullet.createVisualShape(pybullet.GEOM_BOX, halfExtents=list(half_extents), rgbaColor=list(rgba),
                                         physicsClientId=self.client)
        T = np.asarray(T_world_box)
        uid = pybullet.createMultiBody(mass, col, vis, basePosition=T[:3, 3],
                                       baseOrientation=matrix_to_quat(T[:3, :3]), physicsClientId=self.client)
        pybullet.changeDynamics(uid, -1, lateralFriction=friction, physicsClientId=self.client)
        body = Body(self, uid, name, np.eye(4), static=mass == 0.0)
        (self.static if body.static else self.bodies).append(body)
        return body

    def add_table(self, friction: float = 0.5) -> Body:
        """A static table whose top face is z = 0, centred at the tray when there is one."""
        cx, cy = self.tray.centre if self.tray is not None else (0.0, 0.0)
        T = make_transform(np.eye(3), [cx, cy, -TABLE_THICKNESS / 2])
        self.table = self.add_box("table", T, [TABLE_SIZE / 2, TABLE_SIZE / 2, TABLE_THICKNESS / 2], TABLE_RGBA,
                                  friction=friction)
        return self.table

    def add_tray(self, tray: Tray, friction: float = 0.5) -> list[Body]:
        """The tray's four static walls (its floor is the table top)."""
        self.tray = tray
        return [self.add_box(f"tray_wall_{k}", T, half, TRAY_RGBA, friction=friction)
                for k, (T, half) in enumerate(tray.walls())]

    def add_fence(self, centre, half_side: float, height: float, thickness: float = 0.01) -> list[Body]:
        """Four static upright walls around a square (x, y) region of half side ``half_side`` (m)."""
        cx, cy = centre
        out = []
        for k in range(4):
            yaw = np.pi / 2 * k
            offset = (half_side + thickness / 2) * np.array([np.sin(yaw), -np.cos(yaw)])
            R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
            T = make_transform(R, [cx + offset[0], cy + offset[1], height / 2])
            out.append(self.add_box(f"fence_{k}", T, [half_side + thickness, thickness / 2, height / 2]))
        return out

    def add_object(self, name: str, vertices: np.ndarray, faces: np.ndarray, collision_file: Path | None,
                   T_world_body: np.ndarray, mass: float, centre_of_mass: np.ndarray,
                   rgba=(0.8, 0.3, 0.3, 1.0), friction: float = 0.5, static: bool = False,
                   collision_scale: float = 1.0) -> Body:
        """A mesh body: visual = the exact mesh, collision = the convex parts in ``collision_file``.

        vertices: (V, 3) float, faces: (F, 3) int, object frame, metres. collision_file:
        an OBJ whose objects ("o" groups) are convex parts; PyBullet makes a compound of their
        hulls, or None for a static body that is only seen. centre_of_mass: (3,) object
        frame. ``static`` makes a fixed body (mass 0). ``collision_scale``: uniform scale
        applied to the parts of ``collision_file`` (a scaled copy of a cached decomposition).
        """
        vertices = np.asarray(vertices, dtype=np.float64)
        faces = np.asarray(faces, dtype=np.int64)
        if vertices.ndim != 2 or vertices.shape[1] != 3 or faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"{name}: vertices must be (V, 3) and faces (F, 3), got {vertices.shape}, {faces.shape}")
        if collision_file is None:  # visual only (for rendering a recorded scene)
            col, static = -1, True
        else:
            col = pybullet.createCollisionShape(pybullet.GEOM_MESH, fileName=str(collision_file),
                                                meshScale=[collision_scale] * 3, physicsClientId=self.client)
        vis = pybullet.createVisualShape(pybullet.GEOM_MESH, vertices=vertices.tolist(),
                                         indices=faces.reshape(-1).tolist(), rgbaColor=list(rgba),
                                         physicsClientId=self.client)
        if (col < 0 and collision_file is not None) or vis < 0:
            raise RuntimeError(f"{name}: pybullet could not build its shapes from {collision_file}")
        T_body_com = make_transform(np.eye(3), np.asarray(centre_of_mass, dtype=np.float64))
        T_world_com = np.asarray(T_world_body) @ T_body_com
        uid = pybullet.createMultiBody(0.0 if static else mass, col, vis, basePosition=T_world_com[:3, 3],
                                       baseOrientation=matrix_to_quat(T_world_com[:3, :3]),
                                       baseInertialFramePosition=T_body_com[:3, 3], physicsClientId=self.client)
        pybullet.changeDynamics(uid, -1, lateralFriction=friction, physicsClientId=self.client)
        body = Body(self, uid, name, T_body_com, static=static, scale=collision_scale)
        (self.static if static else self.bodies).append(body)
        return body

    def add_urdf(self, name: str, path: Path, T_world_base: np.ndarray, fixed: bool = False) -> int:
        """Load a URDF (a robot); returns its PyBullet id, for the robot classes that wrap it.

        T_world_base: (4, 4) pose of the URDF's base link frame. The body is not a
        :class:`Body` (it has joints); :mod:`cpn_eval.panda` hides its ids.
        """
        T = np.asarray(T_world_base, dtype=np.float64)
        uid = pybullet.loadURDF(str(path), T[:3, 3].tolist(), matrix_to_quat(T[:3, :3]).tolist(),
                                useFixedBase=fixed, flags=pybullet.URDF_USE_INERTIA_FROM_FILE,
                                physicsClientId=self.client)
        if uid < 0:
            raise RuntimeError(f"{name}: pybullet could not load {path}")
        self.robots[name] = uid
        return uid

    def contacts(self, uid: int) -> list[tuple[int, int, int]]:
        """Contacts of body ``uid`` after the last step: [(link of uid, other body id, its link), ...]."""
        pts = pybullet.getContactPoints(bodyA=uid, physicsClientId=self.client)
        return sorted({(int(c[3]), int(c[2]), int(c[4])) for c in pts})

    def body_by_uid(self, uid: int) -> Body | None:
        """The :class:`Body` (dynamic or static) with PyBullet id ``uid``, or None (a robot, or removed)."""
        for body in self.bodies + self.static:
            if body.uid == uid:
                return body
        return None

    def remove(self, body: Body) -> None:
        pybullet.removeBody(body.uid, physicsClientId=self.client)
        for group in (self.bodies, self.static):
            if body in group:
                group.remove(body)

    # ------------------------------------------------------------------ queries

    def in_contact(self, a: Body, b: Body, distance: float = 0.0) -> bool:
        """Whether the collision shapes of a and b are closer than ``distance`` (m)."""
        return len(pybullet.getClosestPoints(a.uid, b.uid, distance, physicsClientId=self.client)) > 0

    def speeds(self) -> tuple[np.ndarray, np.ndarray]:
        """(B,) linear (m/s) and (B,) angular (rad/s) speeds of the dynamic bodies."""
        if not self.bodies:
            return np.zeros(0), np.zeros(0)
        vel = [body.velocity() for body in self.bodies]
        return (np.array([np.linalg.norm(v[0]) for v in vel]), np.array([np.linalg.norm(v[1]) for v in vel]))

    def outside(self, lo, hi) -> list[Body]:
        """Dynamic bodies whose centre of mass lies outside the box [lo, hi] (world, m)."""
        lo, hi = np.asarray(lo), np.asarray(hi)
        out = []
        for body in self.bodies:
            c = body.centre_of_mass()
            if not (np.all(np.isfinite(c)) and np.all(c >= lo) and np.all(c <= hi)):
                out.append(body)
        return out

    # ------------------------------------------------------------------ stepping

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            pybullet.stepSimulation(physicsClientId=self.client)

    def settle(self, timeout: float, speed: float, angular_speed: float, explode_speed: float,
               check_every: int = 12, keep=None) -> SettleResult:
        """Step until every dynamic body is at rest or ``timeout`` simulated seconds have passed.

        At rest: linear speed < ``speed`` (m/s) and angular speed < ``angular_speed`` (rad/s)
        at a check (after every ``check_every`` steps, so at least that many are taken).
        keep: optional (lo, hi) world box; at each check, bodies whose centre of mass
        left it are removed (``SettleResult.removed``) before the speeds are read. A
        linear speed above ``explode_speed`` or a non-finite state stops early with ``exploded``.
        """
        max_steps = max(1, int(np.ceil(timeout / self.time_step)))
        steps, removed = 0, []
        while True:
            n = min(check_every, max_steps - steps)
            self.step(n)
            steps += n
            if keep is not None:
                for body in self.outside(*keep):
                    self.remove(body)
                    removed.append(body.name)
            lin, ang = self.speeds()
            top = float(lin.max()) if len(lin) else 0.0
            if not (np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))) or top > explode_speed:
                return SettleResult(False, True, steps, top, removed)
            if np.all(lin < speed) and np.all(ang < angular_speed):
                return SettleResult(True, False, steps, top, removed)
            if steps >= max_steps:
                return SettleResult(False, False, steps, top, removed)


# ---------------------------------------------------------------------- placing objects


@dataclass
class ObjectShape:
    """What a dynamic object needs in the world: exact mesh, convex parts, mass.

    vertices (V, 3), faces (F, 3): object frame, metres; collision_file: OBJ of
    convex parts; centre_of_mass (3,) object frame; radius: bounding-sphere
    radius about the centre of mass (m); rgba: colour.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    collision_file: Path
    mass: float
    centre_of_mass: np.ndarray
    radius: float
    rgba: tuple = (0.8, 0.3, 0.3, 1.0)
    collision_scale: float = 1.0  # scale applied to the parts of collision_file on load

    def add_to(self, world: World, T_world_body: np.ndarray, friction: float) -> Body:
        return world.add_object(self.name, self.vertices, self.faces, self.collision_file, T_world_body,
                                self.mass, self.centre_of_mass, self.rgba, friction,
                                collision_scale=self.collision_scale)

    def scaled(self, s: float) -> "ObjectShape":
        """A copy uniformly scaled by ``s`` (mass by s^3); the collision file is reused, scaled on load."""
        return dataclasses.replace(self, vertices=self.vertices * s, centre_of_mass=self.centre_of_mass * s,
                                   radius=self.radius * s, mass=self.mass * s ** 3,
                                   collision_scale=self.collision_scale * s)


def _pose_with_com_at(shape: ObjectShape, R: np.ndarray, position) -> np.ndarray:
    """T_world_body with rotation R that puts the centre of mass at ``position``."""
    return make_transform(R, np.asarray(position) - R @ shape.centre_of_mass)


def top_of_bodies(world: World, default: float = 0.0) -> float:
    """Highest z (m) of the dynamic bodies' bounds (``default`` when there are none)."""
    return max([default] + [float(b.aabb()[1, 2]) for b in world.bodies])


def drop_objects(world: World, shapes: list[ObjectShape], rng: np.random.Generator, centre, half_side: float,
                 gap: float, interval: float, friction: float) -> list[Body]:
    """Drop objects one by one from random orientations above a square region, ``interval`` s apart.

    centre: (x, y) of the region, half_side: half its side (m); each object's
    centre of mass starts at a uniform x-y (kept inside by its radius where the
    region allows) and ``gap`` above the highest body, so nothing starts in contact.
    """
    bodies = []
    for shape in shapes:
        R = random_rotation(rng)
        room = max(half_side - shape.radius, 0.0)
        xy = np.asarray(centre) + rng.uniform(-room, room, size=2)
        z = top_of_bodies(world) + gap + shape.radius
        bodies.append(shape.add_to(world, _pose_with_com_at(shape, R, [xy[0], xy[1], z]), friction))
        world.step(max(1, int(round(interval / world.time_step))))
    return bodies


def place_packed(world: World, shapes: list[ObjectShape], rng: np.random.Generator, centre, half_side: float,
                 tries: int, friction: float, clearance: float = 0.002) -> tuple[list[Body], list[str]]:
    """Place objects upright (object z up, random yaw), resting on the floor and touching nothing (as VGN).

    Each object gets up to ``tries`` random x-y positions in the region; one that
    finds no free spot is left out. Returns (bodies placed, names left out).
    """
    bodies, left_out = [], []
    for shape in shapes:
        body = None
        for _ in range(tries):
            yaw = rng.uniform(0.0, 2 * np.pi)
            R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
            verts = shape.vertices @ R.T
            lo, hi = verts.min(axis=0), verts.max(axis=0)
            room = np.maximum(half_side - 0.5 * (hi - lo)[:2], 0.0)
            xy = np.asarray(centre) - 0.5 * (lo + hi)[:2] + rng.uniform(-room, room)
            T = make_transform(R, [xy[0], xy[1], clearance - lo[2]])
            if body is None:
                body = shape.add_to(world, T, friction)
            else:
                body.set_pose(T)
            others = bodies + [b for b in world.static if b is not world.table]  # it may rest on the table
            if not any(world.in_contact(body, other) for other in others):
                break
        else:
            if body is not None:
                world.remove(body)
            left_out.append(shape.name)
            continue
        bodies.append(body)
    return bodies, left_out
