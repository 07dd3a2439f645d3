"""The synthetic scene: a textured room rendered by ray casting, in the Replica NICE-SLAM layout.

``generate(out_dir, seed)`` writes::

    out_dir/results/frame%06d.jpg   colour (JPEG quality 95), references
    out_dir/results/depth%06d.png   uint16 camera-z depth, metres x 6553.5
    out_dir/traj.txt                one row-major 4x4 T_world_cam per line (OpenCV axes)
    out_dir/query/results/..., out_dir/query/traj.txt, out_dir/query/cam_params.txt   queries
    out_dir/cam_params.txt          H, W, fx, fy, cx, cy, png_depth_scale
    out_dir/scene.json              seed, sizes, counts, generator version (written last)

The room (:mod:`jaxloc.data._room`) is a closed box of about 5 x 4 x 2.7 m with cabinets,
shelves, cylinders, pictures and a table, textured with scikit-image's photographs and lit by a
view-independent Lambertian model. References follow a smooth loop (iMAP-like: the camera
looks around, 1.2-1.8 m high, pitched down); queries are random poses 0.3-1 m and >= 20 deg
from the nearest reference that still see mostly content the references saw.

Rendering: embree (``embreex``, trimesh's fast ray backend; trimesh's pure-Python engine as
fallback). Colour averages a 4-sample rotated grid per pixel; depth is the camera z of an
extra ray through the pixel centre, exact up to float32 ray casting and the 1/6553.5 m PNG step.
Deterministic: the same seed gives byte-identical files.

``--rooms N`` makes a building instead: N such rooms in a row, partition walls with a doorway
between neighbours, each room with its own reference loop and queries.

CLI: ``python -m jaxloc.data.synthetic OUT --seed N [--rooms N]``. ``--query-exposure F`` and
``--query-temperature K`` light the queries differently from the references (a brighter or
warmer camera, :func:`lighting_gain`); the references stay byte-identical.

One module though over 400 lines: the ray caster, the trajectories and the writer are the
one generator of the one synthetic layout; its room (geometry, textures) is ``_room.py``.
"""

from __future__ import annotations

import argparse
import ast
import concurrent.futures
import dataclasses
import json
import multiprocessing
import os
import sys
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from jaxloc.data import _room
from jaxloc.data._synthetic_cache import GENERATOR_VERSION
from jaxloc.errors import JaxlocError
from jaxloc.io import atomic_write_text, prepare_out_dir

PNG_DEPTH_SCALE = 6553.5
MAX_DEPTH_M = 65535 / PNG_DEPTH_SCALE
# rotated-grid supersampling offsets (pixels) for colour; depth comes from the pixel centre
_RGSS_OFFSETS = np.array([[0.125, 0.375], [0.375, -0.125], [-0.125, -0.375], [-0.375, 0.125]])
_ROWS_PER_CHUNK = 32


@dataclasses.dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of the synthetic camera (OpenCV axes, pixel centres at integers)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def default(width: int, height: int, focal: Optional[float] = None) -> "Intrinsics":
        """Replica's field of view at any size: f = width / 2, principal point at the centre."""
        f = width / 2.0 if focal is None else float(focal)
        return Intrinsics(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)


# ----------------------------------------------------------------------------- ray casting


class RayCaster:
    """First-hit ray casting on a triangle mesh: embree (``backend="embree"``, via embreex,
    trimesh's fast engine) or trimesh's pure-Python engine (``"trimesh"``, slow);
    ``"auto"`` picks embree when it is installed."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto"):
        if backend not in ("auto", "embree", "trimesh"):
            raise JaxlocError(f"synthetic: unknown ray backend {backend!r}; use auto, embree "
                              "or trimesh")
        if backend in ("auto", "embree"):
            try:
                from embreex import rtcore_scene
                from embreex.mesh_construction import TriangleMesh
            except ImportError:
                if backend == "embree":
                    raise JaxlocError("synthetic: embreex is not installed; pip install "
                                      "embreex or use the trimesh backend") from None
            else:
                self.backend = "embree"
                self._scene = rtcore_scene.EmbreeScene()
                TriangleMesh(scene=self._scene, vertices=vertices.astype(np.float32),
                             indices=faces.astype(np.int32))
                return
        import trimesh

        self.backend = "trimesh"
        self._engine = trimesh.ray.ray_triangle.RayMeshIntersector(
            trimesh.Trimesh(vertices, faces, process=False))

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``origins``, ``dirs`` (N, 3) -> (face (N,) int, -1 = miss; t (N,) in units of |dir|)."""
        if self.backend == "embree":
            out = self._scene.run(origins.astype(np.float32), dirs.astype(np.float32), output=1)
            face = out["primID"].astype(np.int64)
            t = out["tfar"].astype(np.float64)
            face[~np.isfinite(t)] = -1
            return face, np.where(face >= 0, t, np.inf)
        tri, ray, loc = self._engine.intersects_id(origins, dirs, multiple_hits=False,
                                                   return_locations=True)
        face = np.full(len(origins), -1, np.int64)
        t = np.full(len(origins), np.inf)
        if len(ray) == 0:
            return face, t
        face[ray] = tri
        d = dirs[ray]
        t[ray] = np.einsum("ij,ij->i", loc - origins[ray], d) / np.einsum("ij,ij->i", d, d)
        return face, t


def camera_rays(cam: Intrinsics, T_world_cam: np.ndarray, rows: slice,
                offset: np.ndarray = np.zeros(2)) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixels (u, v) + ``offset`` of image ``rows``: origins, dirs (N, 3).

    ``dirs`` has unit camera-z component, ``R ((u - cx)/fx, (v - cy)/fy, 1)``, so the ray
    parameter of a hit *is* its camera-z depth.
    """
    v, u = np.mgrid[rows, 0:cam.width].astype(np.float64)
    d_cam = np.stack([(u.ravel() + offset[0] - cam.cx) / cam.fx,
                      (v.ravel() + offset[1] - cam.cy) / cam.fy, np.ones(u.size)], 1)
    dirs = (d_cam @ T_world_cam[:3, :3].T).astype(np.float32)
    return np.broadcast_to(T_world_cam[:3, 3].astype(np.float32), dirs.shape), dirs


@dataclasses.dataclass(frozen=True)
class World:
    """Everything needed to render: mesh with face attributes, textures, lights."""

    mesh: _room.RoomMesh
    textures: _room.Textures
    lights: _room.Lights


REFERENCE_TEMPERATURE = 6500.0
"""Colour temperature (K) of the references' light: a query at this temperature keeps their
white balance."""


def _illuminant_rgb(temperature: float) -> np.ndarray:
    """RGB (0-255) of a black body at ``temperature`` K, Tanner Helland's fit of the CIE
    colour-matching data (1000-40000 K)."""
    t = float(np.clip(temperature, 1000.0, 40000.0)) / 100.0
    r = 255.0 if t <= 66 else 329.698727446 * (t - 60) ** -0.1332047592
    g = (99.4708025861 * np.log(t) - 161.1195681661 if t <= 66
         else 288.1221695283 * (t - 60) ** -0.0755148492)
    b = 255.0 if t >= 66 else (0.0 if t <= 19 else 138.5177312231 * np.log(t - 10) - 305.0447927307)
    return np.clip(np.array([r, g, b]), 1.0, 255.0)


def lighting_gain(exposure: float = 1.0, temperature: float | None = None) -> np.ndarray:
    """Per-channel colour gain (3,) of a camera with ``exposure`` times the references' and a
    light of colour ``temperature`` K: ``exposure * wb``, ``wb`` the illuminant's RGB at
    ``temperature`` over its RGB at :data:`REFERENCE_TEMPERATURE`, scaled to geometric mean 1
    (so the temperature changes the white balance and ``exposure`` alone the brightness). A
    lower temperature is warmer (red up, blue down)."""
    if not exposure > 0:
        raise JaxlocError(f"synthetic: query exposure {exposure} must be > 0")
    if temperature is None:
        return np.full(3, float(exposure))
    if not 1000.0 <= temperature <= 40000.0:
        raise JaxlocError(f"synthetic: query temperature {temperature} K is outside the "
                          "1000-40000 K the illuminant model covers; pick one inside")
    wb = _illuminant_rgb(temperature) / _illuminant_rgb(REFERENCE_TEMPERATURE)
    return float(exposure) * wb / np.exp(np.mean(np.log(wb)))


def relight(rgb: np.ndarray, gain: np.ndarray | None) -> np.ndarray:
    """Linear colour (H, W, 3) in [0, 1] under the per-channel ``gain`` (None: unchanged),
    clipped to [0, 1] as a sensor saturates."""
    if gain is None:
        return rgb
    return np.clip(rgb * np.asarray(gain, rgb.dtype), 0.0, 1.0)


def render_frame(world: World, caster: RayCaster, cam: Intrinsics, T_world_cam: np.ndarray,
                 antialias: bool = True, gain: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Render (H, W, 3) uint8 RGB and (H, W) float32 camera-z depth (0 where a ray misses).

    Colour: the mean of 4 rotated-grid samples per pixel (or the centre sample alone without
    ``antialias``), under the per-channel ``gain`` (:func:`relight`; None: the references'
    lighting); depth: the centre sample's ray parameter, i.e. its camera z.
    """
    offsets = _RGSS_OFFSETS if antialias else np.zeros((1, 2))
    rgb = np.zeros((cam.height, cam.width, 3), np.float32)
    depth = np.zeros((cam.height, cam.width), np.float32)
    for r0 in range(0, cam.height, _ROWS_PER_CHUNK):
        rows = slice(r0, min(r0 + _ROWS_PER_CHUNK, cam.height))
        origins, dirs = camera_rays(cam, T_world_cam, rows)
        _, t = caster.cast(origins, dirs)
        depth[rows] = np.where(np.isfinite(t), t, 0.0).reshape(-1, cam.width)
        acc = np.zeros((len(t), 3), np.float32)
        for off in offsets:
            origins, dirs = camera_rays(cam, T_world_cam, rows, off)
            face, t = caster.cast(origins, dirs)
            hit = face >= 0
            if not hit.all():
                face, t, origins, dirs = face[hit], t[hit], origins[hit], dirs[hit]
            xyz = origins + t[:, None].astype(np.float32) * dirs
            if hit.all():
                acc += _room.shade(world.mesh, world.textures, world.lights, face, xyz, dirs)
            else:
                acc[hit] += _room.shade(world.mesh, world.textures, world.lights, face, xyz, dirs)
        rgb[rows] = (acc / len(offsets)).reshape(-1, cam.width, 3)
    return np.round(relight(rgb, gain) * 255.0).astype(np.uint8), depth


def cast_depth(caster: RayCaster, cam: Intrinsics, T_world_cam: np.ndarray) -> np.ndarray:
    """(H, W) camera-z depth of the pixel centres only (no shading); inf where a ray misses."""
    origins, dirs = camera_rays(cam, T_world_cam, slice(0, cam.height))
    _, t = caster.cast(origins, dirs)
    return t.reshape(cam.height, cam.width)


# ----------------------------------------------------------------------------- poses


def look_rotation(yaw: float, pitch: float, roll: float = 0.0) -> np.ndarray:
    """R_world_cam (3, 3) for a camera looking along heading ``yaw`` (rad, about world +z from
    +x) and elevation ``pitch`` (rad, > 0 up), rolled by ``roll`` about its optical axis."""
    f = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(f, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(f, right)
    c, s = np.cos(roll), np.sin(roll)
    right, down = c * right + s * down, -s * right + c * down
    return np.stack([right, down, f], 1)


def _pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def reference_trajectory(rng: np.random.Generator, size: tuple[float, float, float],
                         n: int) -> np.ndarray:
    """(n, 4, 4) T_world_cam along one smooth closed loop around the room's centre.

    Position: an ellipse 1.2 m inside the walls with a slowly varying radius and height
    1.5 +- 0.25 m; orientation: heading along the path swung +-(0.7 + 0.2) rad towards the walls
    and across the room, pitch -0.3 +- 0.15 rad, roll +- 0.04 rad. All terms are low-order
    harmonics of the loop parameter, so consecutive frames are close and the loop closes.
    """
    lx, ly, _ = size
    a, b = lx / 2 - 1.2, ly / 2 - 1.2
    phase = rng.uniform(0, 2 * np.pi, 8)
    direction = rng.choice([-1.0, 1.0])
    s = phase[0] + direction * np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    radius = 0.95 + 0.05 * np.sin(2 * s + phase[1])
    xy = np.stack([lx / 2 + a * radius * np.cos(s), ly / 2 + b * radius * np.sin(s)], 1)
    z = 1.5 + 0.25 * np.sin(2 * s + phase[2])
    tangent = np.stack([-a * np.sin(s), b * np.cos(s)], 1) * direction
    yaw = (np.arctan2(tangent[:, 1], tangent[:, 0]) + 0.7 * np.sin(3 * s + phase[3])
           + 0.2 * np.sin(5 * s + phase[4]))
    pitch = -0.3 + 0.15 * np.sin(2 * s + phase[5])
    roll = 0.04 * np.sin(s + phase[6])
    return np.stack([_pose(look_rotation(yaw[i], pitch[i], roll[i]), np.r_[xy[i], z[i]])
                     for i in range(n)])


def rotation_angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray | np.floating:
    """Angle (deg) of R_a^T R_b, broadcast over leading dimensions."""
    tr = np.einsum("...ij,...ij->...", R_a, R_b)
    return np.degrees(np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0)))


@dataclasses.dataclass(frozen=True)
class QueryRules:
    """What makes a query pose acceptable (all distances in metres, angles in degrees)."""

    offset: tuple[float, float] = (0.3, 1.0)       # distance from the reference it derives from
    min_ref_distance: float = 0.3                  # ... and from every reference
    min_ref_angle: float = 20.0                    # angle to the nearest reference (position)
    yaw_change: tuple[float, float] = (25.0, 70.0)
    pitch: tuple[float, float] = (-35.0, 0.0)
    roll: float = 10.0
    wall_margin: float = 0.9                       # camera centre from the walls (> furniture)
    table_margin: float = 0.6                      # camera centre (xy) from the centre table
    height: tuple[float, float] = (1.0, 2.0)
    min_depth: float = 0.45                        # 2nd percentile of the view's depth
    min_median_depth: float = 1.0
    min_coverage: float = 0.7                      # share of the view some reference sees


def _coverage(xyz_world: np.ndarray, refs_T: np.ndarray, ref_depth: np.ndarray,
              grid: Intrinsics) -> float:
    """Share of points ``xyz_world`` (N, 3) visible (depth-consistent) in >= 1 reference.

    ``ref_depth`` (R, h, w) are the references' depths on the coarse camera ``grid``."""
    seen = np.zeros(len(xyz_world), bool)
    for T, d in zip(refs_T, ref_depth):
        p = (xyz_world - T[:3, 3]) @ T[:3, :3]
        z = p[:, 2]
        ok = z > 0.1
        u = np.round(grid.fx * p[:, 0] / np.where(ok, z, 1) + grid.cx).astype(int)
        v = np.round(grid.fy * p[:, 1] / np.where(ok, z, 1) + grid.cy).astype(int)
        ok &= (u >= 0) & (u < grid.width) & (v >= 0) & (v < grid.height)
        dz = np.abs(d[np.clip(v, 0, grid.height - 1), np.clip(u, 0, grid.width - 1)] - z)
        seen |= ok & (dz < 0.05 + 0.03 * z)
    return float(seen.mean())


def sample_queries(rng: np.random.Generator, size: tuple[float, float, float],
                   table_xy: np.ndarray, caster: RayCaster, cam: Intrinsics,
                   refs_T: np.ndarray, n: int, rules: QueryRules = QueryRules(),
                   max_tries: int = 200_000) -> np.ndarray:
    """(n, 4, 4) query T_world_cam: a random reference moved by 0.3-1 m and turned by tens of
    degrees, kept only if it obeys ``rules`` (clear of walls and furniture, looks at content
    at a sensible distance, mostly seen by the references)."""
    if n == 0:
        return np.zeros((0, 4, 4))
    lx, ly, _ = size
    scale = min(1.0, 48.0 / cam.width)
    grid = Intrinsics.default(max(8, round(cam.width * scale)), max(6, round(cam.height * scale)),
                              cam.fx * scale)
    ref_depth = np.stack([cast_depth(caster, grid, T) for T in refs_T])
    out = []
    for _ in range(max_tries):
        if len(out) == n:
            break
        base = refs_T[rng.integers(len(refs_T))]
        direction = rng.normal(size=3) * np.array([1.0, 1.0, 0.4])
        t = base[:3, 3] + direction / np.linalg.norm(direction) * rng.uniform(*rules.offset)
        f = base[:3, 2]
        yaw = np.arctan2(f[1], f[0]) + np.radians(rng.uniform(*rules.yaw_change)) * rng.choice(
            [-1, 1])
        R = look_rotation(yaw, np.radians(rng.uniform(*rules.pitch)),
                          np.radians(rng.uniform(-rules.roll, rules.roll)))
        m = rules.wall_margin
        if not (m <= t[0] <= lx - m and m <= t[1] <= ly - m
                and rules.height[0] <= t[2] <= rules.height[1]
                and np.linalg.norm(t[:2] - table_xy) >= rules.table_margin):
            continue
        dist = np.linalg.norm(refs_T[:, :3, 3] - t, axis=1)
        nearest = int(np.argmin(dist))
        if dist[nearest] < rules.min_ref_distance or rotation_angle_deg(
                refs_T[nearest, :3, :3], R) < rules.min_ref_angle:
            continue
        T = _pose(R, t)
        d = cast_depth(caster, grid, T)
        if not np.isfinite(d).all() or np.percentile(d, 2) < rules.min_depth \
                or np.median(d) < rules.min_median_depth:
            continue
        origins, dirs = camera_rays(grid, T, slice(0, grid.height))
        if _coverage(origins + d.reshape(-1, 1) * dirs, refs_T, ref_depth, grid) \
                < rules.min_coverage:
            continue
        out.append(T)
    if len(out) < n:
        raise JaxlocError(f"synthetic: found only {len(out)} of {n} query poses obeying the "
                          "rules; ask for fewer queries or another --seed")
    return np.stack(out)


# ----------------------------------------------------------------------------- the scene


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """A whole synthetic scene before rendering: world, camera, poses, facts for scene.json."""

    world: World
    camera: Intrinsics
    refs_T: np.ndarray
    queries_T: np.ndarray
    facts: dict


def build_scene(seed: int, width: int, height: int, num_references: int, num_queries: int,
                focal: Optional[float] = None, ray_backend: str = "auto",
                rooms: int = 1) -> tuple[SceneSpec, RayCaster]:
    """Room, lights, trajectory and query poses of ``seed`` (deterministic; no files);
    a building of ``rooms`` rooms (:func:`build_building_scene`) when ``rooms > 1``."""
    if rooms > 1:
        return build_building_scene(seed, width, height, num_references, num_queries, rooms,
                                    focal, ray_backend)
    rng = np.random.default_rng(seed)
    size = (float(rng.uniform(4.6, 5.8)), float(rng.uniform(3.8, 4.6)),
            float(rng.uniform(2.5, 2.9)))
    textures = _room.load_textures()
    parts = _room.room_layout(rng, textures, size)
    mesh = _room.room_mesh(parts)
    lights = _room.room_lights(rng, size)
    caster = RayCaster(mesh.vertices, mesh.faces, ray_backend)
    cam = Intrinsics.default(width, height, focal)
    refs_T = reference_trajectory(rng, size, num_references)
    table_xy = np.array(size[:2]) / 2
    queries_T = sample_queries(rng, size, table_xy, caster, cam, refs_T, num_queries)
    facts = {"room_size_m": [round(s, 6) for s in size], "num_parts": len(parts),
             "num_triangles": int(len(mesh.faces)), "textures": list(textures.names),
             "ray_backend": caster.backend}
    return SceneSpec(World(mesh, textures, lights), cam, refs_T, queries_T, facts), caster


class _ShiftedCaster(RayCaster):
    """A :class:`RayCaster` seen from a frame translated by ``offset`` (a room's own frame)."""

    def __init__(self, caster: RayCaster, offset: np.ndarray):  # noqa: no super(): a view
        self.caster, self.offset, self.backend = caster, offset.astype(np.float32), caster.backend

    def cast(self, origins: np.ndarray, dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.caster.cast(origins + self.offset, dirs)


def _shift(T: np.ndarray, offset: np.ndarray) -> np.ndarray:
    T = T.copy()
    T[..., :3, 3] += offset
    return T


def build_building_scene(seed: int, width: int, height: int, num_references: int,
                         num_queries: int, rooms: int, focal: Optional[float] = None,
                         ray_backend: str = "auto") -> tuple[SceneSpec, RayCaster]:
    """A building of ``rooms`` furnished rooms in a row joined by doorways
    (:func:`jaxloc.data._room.building_layout`): each room has its own reference loop and
    queries (references and queries split evenly over the rooms, the first rooms taking the
    remainder), obeying :class:`QueryRules` inside their room."""
    if rooms < 1 or num_references < 2 * rooms:
        raise JaxlocError(f"synthetic: {rooms} room(s) need >= 2 references each (got "
                          f"{num_references}); pass more --num-references or fewer --rooms")
    rng = np.random.default_rng(seed)
    size = (0.0, float(rng.uniform(3.8, 4.6)), float(rng.uniform(2.5, 2.9)))
    lengths = rng.uniform(4.6, 5.8, rooms)
    textures = _room.load_textures()
    building = _room.building_layout(rng, textures, rooms, size, lengths)
    mesh = _room.room_mesh(building.parts)
    lights = _room.building_lights(rng, building)
    caster = RayCaster(mesh.vertices, mesh.faces, ray_backend)
    cam = Intrinsics.default(width, height, focal)
    refs, queries = [], []
    for i, (n_ref, n_q) in enumerate(zip(_split(num_references, rooms),
                                         _split(num_queries, rooms))):
        lo, room = building.rooms_lo[i], tuple(building.rooms_hi[i] - building.rooms_lo[i])
        refs_room = reference_trajectory(rng, room, n_ref)
        q = sample_queries(rng, room, np.array(room[:2]) / 2, _ShiftedCaster(caster, lo), cam,
                           refs_room, n_q)
        refs.append(_shift(refs_room, lo))
        queries.append(_shift(q, lo))
    facts = {"rooms": rooms, "rooms_lo_m": building.rooms_lo.round(6).tolist(),
             "rooms_hi_m": building.rooms_hi.round(6).tolist(),
             "doors_lo_m": building.doors_lo.round(6).tolist(),
             "doors_hi_m": building.doors_hi.round(6).tolist(),
             "num_parts": len(building.parts), "num_triangles": int(len(mesh.faces)),
             "textures": list(textures.names), "ray_backend": caster.backend}
    return SceneSpec(World(mesh, textures, lights), cam, np.concatenate(refs),
                     np.concatenate(queries), facts), caster


def _split(n: int, parts: int) -> list[int]:
    """``n`` split into ``parts`` near-equal counts, the first ones taking the remainder."""
    return [n // parts + (i < n % parts) for i in range(parts)]


def _format_pose(T: np.ndarray) -> str:
    return " ".join(f"{x:.17g}" for x in np.asarray(T, np.float64).ravel())


def _write_frame(folder: Path, index: int, rgb: np.ndarray, depth: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(folder / f"frame{index:06d}.jpg"), rgb[:, :, ::-1],
                       [cv2.IMWRITE_JPEG_QUALITY, 95]):
        raise JaxlocError(f"{folder}: cannot write frame{index:06d}.jpg; check the folder")
    d = np.clip(np.round(depth.astype(np.float64) * PNG_DEPTH_SCALE), 0, 65535).astype(np.uint16)
    if not cv2.imwrite(str(folder / f"depth{index:06d}.png"), d):
        raise JaxlocError(f"{folder}: cannot write depth{index:06d}.png; check the folder")


def _cam_params(cam: Intrinsics) -> str:
    return (f"H {cam.height}\nW {cam.width}\nfx {cam.fx!r}\nfy {cam.fy!r}\ncx {cam.cx!r}\n"
            f"cy {cam.cy!r}\npng_depth_scale {PNG_DEPTH_SCALE!r}\n")


_WORKER: dict = {}


def _worker_init(world: World, cam: Intrinsics, antialias: bool, ray_backend: str) -> None:
    _WORKER.update(world=world, cam=cam, antialias=antialias,
                   caster=RayCaster(world.mesh.vertices, world.mesh.faces, ray_backend))


def _render_task(folder: str, index: int, T_world_cam: np.ndarray, gain=None) -> int:
    w = _WORKER
    rgb, depth = render_frame(w["world"], w["caster"], w["cam"], T_world_cam, w["antialias"],
                              gain)
    _write_frame(Path(folder), index, rgb, depth)
    return int(rgb.shape[0] * rgb.shape[1] * (len(_RGSS_OFFSETS) if w["antialias"] else 1))


def _workers_can_start() -> bool:
    """Whether spawned worker processes can start here.

    A spawned worker re-imports the main script (as ``__mp_main__``), which re-runs its top
    level: a call made there outside an ``if __name__ == "__main__":`` block would run again in
    every worker, which cannot start processes while it bootstraps, and the pool never
    finishes. So workers are used unless this call comes from such unguarded top-level code of
    a main *script* (``python -c``, ``python -m`` and interactive sessions re-import nothing
    that runs it).
    """
    main = sys.modules.get("__main__")
    path = getattr(main, "__file__", None)
    if path is None or getattr(main, "__spec__", None) is not None:
        return True
    top = sys._getframe()
    while top is not None and not (top.f_globals is vars(main)
                                   and top.f_code.co_name == "<module>"):
        top = top.f_back
    if top is None:
        return True  # not called from the script's top level
    try:
        tree = ast.parse(Path(path).read_bytes())
    except (OSError, SyntaxError, ValueError):
        return False
    return any(isinstance(node, ast.If) and "__main__" in ast.unparse(node.test)
               and node.lineno <= top.f_lineno <= (node.end_lineno or node.lineno)
               for node in tree.body)


def generate(out_dir: Path, seed: int = 0, width: int = 600, height: int = 340,
             num_references: int = 200, num_queries: int = 60, focal: Optional[float] = None,
             antialias: bool = True, workers: Optional[int] = None,
             progress: bool = True, ray_backend: str = "auto", rooms: int = 1,
             query_exposure: float = 1.0, query_temperature: Optional[float] = None) -> Path:
    """Write the synthetic scene of ``seed`` to ``out_dir`` (layout in the module docstring).

    Args:
        out_dir: scene folder (created; existing frames are overwritten).
        seed: scene seed: room, furniture, textures, lights, trajectory, queries.
        width, height: image size (default 600 x 340, half of Replica's 1200 x 680).
        num_references: frames along the reference loop.
        num_queries: query frames.
        focal: fx = fy in pixels (default width / 2, Replica's field of view).
        antialias: 4 colour samples per pixel (else the centre sample only).
        workers: rendering processes (default: the CPU count, at most 8; 1 = in-process).
        progress: show a tqdm bar.
        ray_backend: ``"auto"``, ``"embree"`` or ``"trimesh"`` (see :class:`RayCaster`); the
            backends agree to float32 precision, so the files do not depend on it in practice.
        rooms: 1 = the room; more = a building of that many rooms joined by doorways
            (:func:`build_building_scene`), for maps of millions of points.
        query_exposure, query_temperature: the queries' lighting (:func:`lighting_gain`); the
            defaults light them as the references, and the references never change.
    Returns:
        ``out_dir``. ``scene.json`` is written last, so its presence marks a complete scene.
    """
    from tqdm import tqdm

    if width < 16 or height < 16:
        raise JaxlocError(f"synthetic: image size {width}x{height} is too small; use >= 16x16")
    if num_references < 2 or num_queries < 0:
        raise JaxlocError(f"synthetic: need >= 2 references and >= 0 queries (got "
                          f"{num_references}, {num_queries})")
    relit = query_exposure != 1.0 or query_temperature is not None
    gain = lighting_gain(query_exposure, query_temperature) if relit else None
    out_dir = prepare_out_dir(Path(out_dir))
    spec, caster = build_scene(seed, width, height, num_references, num_queries, focal,
                               ray_backend, rooms)
    folders = {"ref": out_dir / "results", "query": out_dir / "query" / "results"}
    (out_dir / "scene.json").unlink(missing_ok=True)
    for f in folders.values():
        f.mkdir(parents=True, exist_ok=True)
        for stale in [*f.glob("frame[0-9]*.jpg"), *f.glob("depth[0-9]*.png")]:
            stale.unlink()   # frames of an earlier, longer scene would be read as ours
    tasks = [(str(folders["ref"]), i, T) for i, T in enumerate(spec.refs_T)]
    tasks += [(str(folders["query"]), i, T, gain) for i, T in enumerate(spec.queries_T)]
    workers = min(os.cpu_count() or 1, 8) if workers is None else max(1, int(workers))
    if workers > 1 and not _workers_can_start():
        print(f"synthetic: rendering in one process: {sys.modules['__main__'].__file__} calls "
              "this outside an `if __name__ == \"__main__\":` block, so worker processes "
              "cannot start", file=sys.stderr)
        workers = 1
    bar = tqdm(total=len(tasks), desc=f"synthetic seed {seed}", unit="frame",
               disable=not progress)
    if workers == 1:
        _worker_init(spec.world, spec.camera, antialias, caster.backend)
        for task in tasks:
            _render_task(*task)
            bar.update()
    else:
        ctx = multiprocessing.get_context("spawn")
        with concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=ctx, initializer=_worker_init,
                initargs=(spec.world, spec.camera, antialias, caster.backend)) as pool:
            for fut in concurrent.futures.as_completed([pool.submit(_render_task, *t)
                                                        for t in tasks]):
                fut.result()
                bar.update()
    bar.close()
    for name, poses in (("traj.txt", spec.refs_T), ("query/traj.txt", spec.queries_T)):
        atomic_write_text(out_dir / name, "".join(_format_pose(T) + "\n" for T in poses))
    atomic_write_text(out_dir / "cam_params.txt", _cam_params(spec.camera))
    atomic_write_text(out_dir / "query" / "cam_params.txt", _cam_params(spec.camera))
    facts = {"generator": "jaxloc.data.synthetic", "generator_version": GENERATOR_VERSION,
             "seed": int(seed), "width": width, "height": height,
             "fx": spec.camera.fx, "fy": spec.camera.fy, "cx": spec.camera.cx,
             "cy": spec.camera.cy, "png_depth_scale": PNG_DEPTH_SCALE,
             "num_references": num_references, "num_queries": num_queries,
             "antialias_samples": len(_RGSS_OFFSETS) if antialias else 1, **spec.facts}
    if relit:
        facts.update(query_exposure=float(query_exposure), query_temperature=query_temperature,
                     query_gain=[float(x) for x in gain])
    atomic_write_text(out_dir / "scene.json", json.dumps(facts, indent=2) + "\n")
    return out_dir


def main(argv: Optional[Sequence[str]] = None) -> int:
    """``python -m jaxloc.data.synthetic OUT [...]`` (wrap it in :func:`jaxloc.cli.main_guard`
    for one-line errors, as ``__main__`` does)."""
    from jaxloc.cli import nonneg_int, positive_float, positive_int  # CLI plumbing

    parser = argparse.ArgumentParser(
        prog="python -m jaxloc.data.synthetic",
        description="Render the synthetic textured room (Replica NICE-SLAM layout) into OUT.")
    parser.add_argument("out", type=Path, help="output scene folder")
    parser.add_argument("--seed", type=nonneg_int, default=0,
                        help="scene seed (default: %(default)s)")
    parser.add_argument("--width", type=positive_int, default=600,
                        help="image width (default: %(default)s)")
    parser.add_argument("--height", type=positive_int, default=340,
                        help="image height (default: %(default)s)")
    parser.add_argument("--num-references", type=positive_int, default=200,
                        help="reference frames (default: %(default)s)")
    parser.add_argument("--num-queries", type=nonneg_int, default=60,
                        help="query frames (default: %(default)s)")
    parser.add_argument("--rooms", type=positive_int, default=1,
                        help="rooms: more than 1 makes a building of rooms in a row joined by "
                             "doorways (default: %(default)s)")
    parser.add_argument("--no-antialias", action="store_true",
                        help="one colour sample per pixel instead of 4 (faster, aliased)")
    parser.add_argument("--workers", type=positive_int, default=None,
                        help="rendering processes (default: CPU count, at most 8)")
    parser.add_argument("--query-exposure", type=positive_float, default=1.0,
                        help="queries' exposure, times the references' (default: %(default)s)")
    parser.add_argument("--query-temperature", type=positive_float, default=None,
                        help="colour temperature (K) of the queries' light; the references' is "
                        f"{REFERENCE_TEMPERATURE:.0f} K, lower is warmer (default: unchanged)")
    parser.add_argument("--debug", action="store_true", help="show full tracebacks on errors")
    args = parser.parse_args(argv)
    import time

    prepare_out_dir(args.out)  # before any rendering
    t0 = time.perf_counter()
    out = generate(args.out, seed=args.seed, width=args.width, height=args.height,
                   num_references=args.num_references, num_queries=args.num_queries,
                   antialias=not args.no_antialias, workers=args.workers, rooms=args.rooms,
                   query_exposure=args.query_exposure, query_temperature=args.query_temperature)
    print(f"wrote {out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    from jaxloc.cli import main_guard

    raise SystemExit(main_guard(main)())
