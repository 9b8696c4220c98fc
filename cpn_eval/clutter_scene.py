"""Worlds for clutter removal: objects, their placement, the cameras that look at them.

Two protocols (README "cpn eval-clutter"):

- ``arm``: the make-scenes world (table, tray centred on the TSDF grid,
  pile / packed / stacked placement of :mod:`cpn_data.scenes`) with the Panda
  arm standing ``eval.arm_reach`` metres from the tray centre along -x.
- ``hand``: the VGN protocol of Breyer et al. 2020: a cube workspace of side
  ``eval.workspace`` (0.3 m) centred on the grid, its floor 0.05 m below the
  table top, no tray. Pile: objects dropped one at a time from 0.2 m above the
  table at a uniform x-y in the middle third of the workspace, random
  orientation, inside a box that is removed once they rest. Packed: objects
  stood upright with a random yaw at x-y in U(0.08, 0.22) m of the workspace,
  a placement touching another rejected, 12 tries in all. Objects that leave
  the workspace are removed.

Objects come from any object set (:func:`cpn_data.objects.resolve_objects`):
the mesh (a URDF's collision mesh) is repaired (one that cannot be is used
as it is, its mass from its convex hull), concave ones are split by
V-HACD (cached under ``OUT/collision``; PyBullet would otherwise collide with
the hull), and a URDF's ``<contact><lateral_friction>`` is kept.
"""
from __future__ import annotations

import dataclasses
import functools
import types
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from cpn_data import camera
from cpn_data.errors import InputError
from cpn_data.geometry import make_transform, random_rotation
from cpn_data.grid import Grid
from cpn_data.mesh import _from_manifold, check_mesh, repair
from cpn_data.objects import ObjectSpec, load_object_mesh
from cpn_data.scenes import object_shape, settle_scene
from cpn_data.simulation import ObjectShape, World

VGN_TABLE_HEIGHT = 0.05  # the table top lies this far above the workspace floor (VGN)
VGN_DROP_HEIGHT = 0.2  # pile: objects start this far above the table (m)
VGN_PACKED_RANGE = (0.08, 0.22)  # packed: x-y range in the 0.3 m workspace (m)
VGN_PACKED_TRIES = 12  # packed: placements tried in all
VGN_REST_TIMEOUT = 1.0  # s waited for the pile to rest after each drop
VGN_BOX_HEIGHT = 0.2  # walls of the temporary box around the workspace (m)
PLACE_CLEARANCE = 0.002  # packed: objects start this far above the table (m)
REST_SPEED = 0.01  # m/s
REST_ANGULAR_SPEED = 0.2  # rad/s
EXPLODE_SPEED = 6.0  # m/s


def _urdf_friction(path: str) -> float | None:
    """The URDF's <contact><lateral_friction value>, or None."""
    try:
        node = ET.parse(path).getroot().find(".//contact/lateral_friction")
    except (ET.ParseError, OSError):
        return None
    return float(node.get("value")) if node is not None and node.get("value") else None


@functools.lru_cache(maxsize=512)
def _shape(cfg, spec: ObjectSpec, cache_dir: str) -> tuple[ObjectShape, float]:
    """The object's simulated shape and friction; InputError naming its source for the meshes label-meshes
    rejects before repair (non-finite vertices, a size that looks like millimetres or is too small)."""
    mesh = load_object_mesh(spec)
    check_mesh(mesh, spec.source, cfg.objects.mm_extent, cfg.objects.min_extent)
    try:
        m, watertight = _from_manifold(repair(mesh, spec.name, cfg.objects.merge_gap)[0]), True
    except InputError:  # e.g. non-manifold edges: simulate the mesh as it is, mass from its hull
        m, watertight = mesh, False
    lab = types.SimpleNamespace(object=spec.name, vertices=np.asarray(m.vertices), faces=np.asarray(m.faces))
    shape = object_shape(cfg, lab, [Path(cache_dir)], (0.8, 0.3, 0.3, 1.0))
    if not watertight:
        hull = m.convex_hull
        com = np.asarray(hull.center_mass, dtype=np.float64)
        shape = dataclasses.replace(shape, centre_of_mass=com, mass=max(cfg.scene.density * hull.volume,
                                                                       cfg.scene.min_mass),
                                    radius=float(np.linalg.norm(lab.vertices - com, axis=1).max()))
    friction = _urdf_friction(spec.path) if spec.kind == "urdf" else None
    return shape, cfg.scene.friction if friction is None else friction


def object_shapes(cfg, specs: list[ObjectSpec], cache_dir: Path, rng: np.random.Generator,
                  scale_range: tuple[float, float]) -> list[tuple[ObjectShape, float]]:
    """Simulation shapes of ``specs``, each scaled by U(scale_range) and coloured: [(shape, friction), ...]."""
    out = []
    for spec in specs:
        shape, friction = _shape(cfg, spec, str(cache_dir))
        s = rng.uniform(*scale_range)
        colour = (*rng.uniform(0.2, 0.9, size=3), 1.0)
        out.append((dataclasses.replace(shape.scaled(s), rgba=colour), friction))
    return out


# ---------------------------------------------------------------------- the workspace


def grid_centre(cfg) -> np.ndarray:
    """(3,) world x-y centre of the TSDF grid on the table top (z = 0)."""
    grid = Grid.from_config(cfg.tsdf)
    return np.array([grid.origin[0] + 0.5 * grid.shape[0] * grid.voxel_size,
                     grid.origin[1] + 0.5 * grid.shape[1] * grid.voxel_size, 0.0])


def workspace_bounds(cfg) -> tuple[np.ndarray, np.ndarray]:
    """(lo, hi) world box of the workspace: an object whose centre of mass leaves it is removed.

    hand: the VGN cube (side eval.workspace, floor 0.05 m below the table top);
    arm: the tray's inner footprint (:func:`cpn_data.scenes.workspace_bounds`).
    """
    if cfg.eval.robot == "hand":
        c, half = grid_centre(cfg), 0.5 * cfg.eval.workspace
        return (np.array([c[0] - half, c[1] - half, -VGN_TABLE_HEIGHT]),
                np.array([c[0] + half, c[1] + half, cfg.eval.workspace - VGN_TABLE_HEIGHT]))
    from cpn_data.scenes import workspace_bounds as tray_bounds

    return tray_bounds(cfg)


def remove_outside(world: World, cfg) -> list[str]:
    """Remove the objects outside the workspace; returns their names."""
    gone = world.outside(*workspace_bounds(cfg))
    for body in gone:
        world.remove(body)
    return [b.name for b in gone]


def wait_to_rest(world: World, timeout: float) -> None:
    world.settle(timeout, REST_SPEED, REST_ANGULAR_SPEED, np.inf)


def _vgn_pile(world: World, cfg, shapes, rng) -> None:
    ecfg = cfg.eval
    c, half = grid_centre(cfg), 0.5 * ecfg.workspace
    box = world.add_fence(c[:2], half, VGN_BOX_HEIGHT)
    for shape, friction in shapes:
        xy = c[:2] + rng.uniform(-half / 3, half / 3, size=2)
        R = random_rotation(rng)
        T = make_transform(R, np.array([xy[0], xy[1], VGN_DROP_HEIGHT]) - R @ shape.centre_of_mass)
        shape.add_to(world, T, friction)
        wait_to_rest(world, VGN_REST_TIMEOUT)
    for wall in box:
        world.remove(wall)


def _vgn_packed(world: World, cfg, shapes, rng) -> None:
    c = grid_centre(cfg)
    lo, hi = (v - 0.15 for v in VGN_PACKED_RANGE)  # VGN's range in its 0.3 m workspace, about the centre
    scale = cfg.eval.workspace / 0.3
    placed = 0
    for attempt in range(VGN_PACKED_TRIES):
        if placed == len(shapes):
            break
        shape, friction = shapes[placed]
        yaw = rng.uniform(0.0, 2 * np.pi)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        xy = c[:2] + scale * rng.uniform(lo, hi, size=2)
        z_min = float((shape.vertices @ R.T)[:, 2].min())
        body = shape.add_to(world, make_transform(R, [xy[0], xy[1], PLACE_CLEARANCE - z_min]), friction)
        world.step()
        if any(world.in_contact(body, other) for other in world.bodies if other is not body):
            world.remove(body)
            continue
        wait_to_rest(world, VGN_REST_TIMEOUT)
        remove_outside(world, cfg)
        placed += 1


def build_world(cfg, specs: list[ObjectSpec], cache_dir: Path, rng: np.random.Generator) -> tuple[World, dict]:
    """A settled world with the objects ``specs`` placed by the protocol of ``cfg.eval`` (robot, mode).

    Returns (world, info) with info = placed objects, removed ones. The robot is not added.
    """
    ecfg = cfg.eval
    scale = ecfg.packed_scale if ecfg.mode == "packed" else ecfg.pile_scale
    shapes = object_shapes(cfg, specs, cache_dir, rng, scale)
    if ecfg.robot == "arm":
        scfg = dataclasses.replace(cfg, scene=dataclasses.replace(cfg.scene, mode=ecfg.mode))
        frictions = {s.name: f for s, f in shapes}
        world, info = settle_scene(scfg, [s for s, _ in shapes], rng)
        for body in world.bodies:  # settle_scene uses scene.friction; keep each object's own
            body.set_friction(frictions.get(body.name, cfg.scene.friction))
        return world, {"placed": len(world.bodies), "removed": info["removed"] + info["left_out"]}
    world = World(time_step=cfg.scene.time_step)
    world.add_table(cfg.scene.friction)
    try:
        if ecfg.mode == "packed":
            _vgn_packed(world, cfg, shapes, rng)
        else:  # pile; stacked drops into a box of stacked_region times the workspace
            if ecfg.mode == "stacked":
                cfg = _narrow(cfg)
            _vgn_pile(world, cfg, shapes, rng)
        wait_to_rest(world, cfg.scene.settle_time)
        removed = remove_outside(world, cfg)
    except BaseException:
        world.close()
        raise
    return world, {"placed": len(world.bodies), "removed": removed}


def _narrow(cfg):
    return dataclasses.replace(cfg, eval=dataclasses.replace(cfg.eval, workspace=cfg.eval.workspace *
                                                             cfg.scene.stacked_region))


# ---------------------------------------------------------------------- cameras


def hand_views(cfg) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """The VGN views: (K (3, 3), T_cam_world (V, 4, 4), (width, height)).

    ``eval.hand_views`` cameras on a circle of radius ``eval.hand_radius`` at
    ``eval.hand_polar`` degrees from the vertical, looking at the centre of the
    workspace's floor (0.05 m below the table top); fx = fy = ``eval.hand_focal``.
    """
    e = cfg.eval
    K = np.array([[e.hand_focal, 0.0, 0.5 * e.hand_width], [0.0, e.hand_focal, 0.5 * e.hand_height],
                  [0.0, 0.0, 1.0]])
    target = grid_centre(cfg) - np.array([0.0, 0.0, VGN_TABLE_HEIGHT])
    theta = np.deg2rad(e.hand_polar)
    views = []
    for k in range(e.hand_views):
        phi = 2 * np.pi * k / e.hand_views
        eye = target + e.hand_radius * np.array([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi),
                                                 np.cos(theta)])
        views.append(camera.look_at(eye, target))
    return K, np.stack(views), (e.hand_width, e.hand_height)


def obstacles(world: World) -> list[tuple[np.ndarray, np.ndarray]]:
    """Known static obstacles besides the table: the tray walls as (T_world_box (4, 4), half_extents (3,))."""
    return list(world.tray.walls()) if world.tray is not None else []
