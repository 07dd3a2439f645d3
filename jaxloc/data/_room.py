"""The synthetic room: photo textures, a random furniture layout, its triangle mesh and shading.

World frame: metres, z up, the room spans ``[0, Lx] x [0, Ly] x [0, Lz]`` (closed: floor,
ceiling, four walls), so every ray from inside hits a surface.

Every surface is textured with a real photograph shipped inside scikit-image (``skimage.data``,
nothing downloaded). Texture coordinates come from the hit point: a planar mapping per face
(the two world axes in the face's plane, so an image is upright on a wall) and a cylindrical
mapping on cylinder sides; textures repeat with mirroring, so tiling has no seams. Shading is
Lambertian (view-independent, no shadows), two point lights below the ceiling and a
directional one: ``albedo * (a + s max(0, n.l_sun) + sum_l I_l max(0, n.l_l) / (1 + d_l^2/r0^2))``.

A building (:func:`building_layout`) is several such rooms in a row, partition walls with a
doorway between neighbours, inside one shell.

One module though over 400 lines: layout, mesh and shading share the part/material records
and the texture atlas; split apart, each would import the others' internals.
"""

from __future__ import annotations

import dataclasses

import numpy as np

TEXTURE_SIZE = 256  # texels per photo side; a photo covers 0.5-2 m, i.e. 2-8 mm per texel

# name -> (loader attribute, crop fraction of the central square). Colour photos first.
# Left out for large uniform areas (more than 10 % of 16 x 16-texel blocks with std < 0.03):
# rocket and camera (sky), retina (fundus), clock (wall).
_PHOTOS = (("astronaut", 1.0), ("coffee", 1.0), ("chelsea", 1.0), ("immunohistochemistry", 1.0),
           ("stereo_motorcycle", 1.0), ("brick", 1.0), ("grass", 1.0), ("gravel", 1.0),
           ("coins", 1.0), ("page", 1.0), ("text", 1.0), ("moon", 1.0), ("cell", 0.8))

_FINE_GRAINED = ("brick", "grass", "gravel", "text", "page", "immunohistochemistry", "moon")

# Face slots: the six axis directions of a face normal, then "cylinder side".
_DIRECTIONS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]],
                       np.float64)
_SLOTS = 7
_CYL_SLOT = 6


@dataclasses.dataclass(frozen=True)
class Textures:
    """Photo textures and whether each was grey (``grey`` (T,)).

    ``images`` (T, 2S, 2S, 3) uint8 holds each S x S photo mirror-tiled 2 x 2 (one period of a
    mirrored repeat), so a lookup wraps with a bit mask and tiling shows no seams.
    """

    names: tuple[str, ...]
    images: np.ndarray
    grey: np.ndarray


def load_textures(size: int = TEXTURE_SIZE) -> Textures:
    """The skimage photos, centre-square cropped, area-resized to ``size`` (a power of two),
    local contrast equalised (CLAHE on lightness) and stretched to [0.15, 0.95].

    A photo that this scikit-image install cannot load offline is skipped (its name is then
    missing from ``names``, which the generator records in scene.json).
    """
    import cv2
    import skimage.data

    if size < 2 or size & (size - 1):
        raise ValueError(f"texture size must be a power of two (got {size})")
    names, images, grey = [], [], []
    for name, crop in _PHOTOS:
        try:
            img = getattr(skimage.data, name)()
        except Exception:  # noqa: BLE001 - a photo absent from this install is simply skipped
            continue
        if isinstance(img, tuple):  # stereo_motorcycle -> (left, right, disparity)
            img = img[0]
        img = np.asarray(img)
        is_grey = img.ndim == 2
        img = np.repeat(img[:, :, None], 3, 2) if is_grey else img[:, :, :3]
        img = img.astype(np.float32) / (255.0 if img.dtype == np.uint8 else max(img.max(), 1))
        h, w = img.shape[:2]
        side = int(min(h, w) * crop)
        y0, x0 = (h - side) // 2, (w - side) // 2
        img = cv2.resize(img[y0:y0 + side, x0:x0 + side], (size, size),
                         interpolation=cv2.INTER_AREA if side >= size else cv2.INTER_CUBIC)
        # local contrast (CLAHE on lightness) so that no photo region is nearly uniform
        lab = cv2.cvtColor(np.round(np.clip(img, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2LAB)
        lab[:, :, 0] = cv2.createCLAHE(clipLimit=2.5, tileGridSize=(4, 4)).apply(lab[:, :, 0])
        img = cv2.cvtColor(lab, cv2.COLOR_LAB2RGB).astype(np.float32) / 255.0
        lo, hi = np.percentile(img, [2.0, 98.0])
        img = np.clip((img - lo) / max(hi - lo, 1e-3), 0.0, 1.0) * 0.8 + 0.15
        img = np.round(img * 255.0).astype(np.uint8)
        img = np.concatenate([img, img[:, ::-1]], 1)
        names.append(name)
        images.append(np.concatenate([img, img[::-1]], 0))
        grey.append(is_grey)
    return Textures(tuple(names), np.stack(images), np.array(grey))


@dataclasses.dataclass(frozen=True)
class Part:
    """One textured solid of the room.

    Attributes:
        kind: ``"room"`` (inward-facing box), ``"box"`` or ``"cylinder"`` (axis along z).
        lo, hi: (3,) axis-aligned bounds in metres (a cylinder's bounding box).
        texture: (7,) texture index per face slot (+x, -x, +y, -y, +z, -z, cylinder side).
        tint: (7, 3) RGB multiplier per slot (colours grey photos).
        offset: (7, 2) texture-coordinate offset per slot (different crops on each side).
        scale: (7,) metres covered by one photo width, per slot.
    """

    kind: str
    lo: np.ndarray
    hi: np.ndarray
    texture: np.ndarray
    tint: np.ndarray
    offset: np.ndarray
    scale: np.ndarray


def _tint(rng: np.random.Generator, grey: bool | np.bool_) -> np.ndarray:
    """An RGB multiplier with max 1: a random colour for a grey photo, near-white otherwise."""
    if grey:
        hue, sat = rng.uniform(0, 2 * np.pi), rng.uniform(0.25, 0.6)
        tint = 1.0 - sat * (0.5 + 0.5 * np.cos(hue + np.array([0.0, 2.1, 4.2])))
    else:
        tint = rng.uniform(0.85, 1.0, 3)
    return tint / tint.max()


def _material(rng: np.random.Generator, textures: Textures, scale_range):
    """Texture/tint/offset/scale of the 7 face slots of a part: one photo, tint and scale for
    the whole part, a random offset per slot (every side shows another crop)."""
    tex = int(rng.integers(0, len(textures.names)))
    tint = _tint(rng, textures.grey[tex])
    offset = rng.uniform(0, 2, size=(_SLOTS, 2))
    scale = rng.uniform(*scale_range)
    return (np.full(_SLOTS, tex), np.tile(tint, (_SLOTS, 1)), offset, np.full(_SLOTS, scale))


def _box(rng, textures, lo, hi, scale_range=(0.5, 1.2)) -> Part:
    return Part("box", np.asarray(lo, float), np.asarray(hi, float),
                *_material(rng, textures, scale_range))


def _cylinder(rng, textures, cx, cy, radius, z0, z1) -> Part:
    tex, tint, offset, scale = _material(rng, textures, (0.5, 1.2))
    # a seamless wrap: the circumference must be an even number of photo widths (mirrored tiling)
    k = max(1, int(round(np.pi * radius / 0.6)))
    scale[_CYL_SLOT] = np.pi * radius / k
    return Part("cylinder", np.array([cx - radius, cy - radius, z0]),
                np.array([cx + radius, cy + radius, z1]), tex, tint, offset, scale)


def _shell(rng: np.random.Generator, textures: Textures,
           size: tuple[float, float, float]) -> Part:
    """The inward-facing box ``[0, size]``: floor, ceiling and four walls."""
    # six different photos: walls at 1.3-2 m per photo (an identical mirror-period copy is
    # >= 2.6 m away); floor and ceiling, seen at grazing angles, fine-grained ones at 0.4-0.8 m
    n = len(textures.names)
    fine = [i for i, name in enumerate(textures.names) if name in _FINE_GRAINED]
    fine = fine if len(fine) >= 2 else list(range(n))
    tex = np.zeros(_SLOTS, np.int64)
    tex[4:6] = rng.choice(fine, size=2, replace=False)
    rest = [i for i in range(n) if i not in tex[4:6]]
    tex[0:4] = rng.choice(rest, size=4, replace=len(rest) < 4)
    tint = np.stack([_tint(rng, textures.grey[i]) for i in tex])
    offset = rng.uniform(0, 2, size=(_SLOTS, 2))
    scale = np.r_[rng.uniform(1.3, 2.0, 4), rng.uniform(0.4, 0.8, 2), 1.0]
    return Part("room", np.zeros(3), np.array(size, float), tex, tint, offset, scale)


def room_layout(rng: np.random.Generator, textures: Textures,
                size: tuple[float, float, float],
                keep_clear: tuple[tuple[int, float, float], ...] = ()) -> list[Part]:
    """A closed room of ``size`` (Lx, Ly, Lz) with furniture along the walls and a centre table.

    The walls' 1.2 m band holds cabinets, shelves, cylinders (bins, lamps) and framed pictures;
    the middle of the room stays free for the camera except a small table at the centre.
    ``keep_clear`` lists ``(wall, u0, u1)`` spans (walls 0: y = 0, 1: y = Ly, 2: x = 0,
    3: x = Lx; ``u`` along the wall) where no furniture or picture goes (doorways); without
    it the random draws, hence the layout, are those of a room without doors.
    """
    lx, ly, lz = size

    def blocked(wall, u0, u1):
        return any(w == wall and u0 < b and a < u1 for w, a, b in keep_clear)
    parts = [_shell(rng, textures, size)]

    def place(u0, u1, depth, z0, z1, wall):
        """Box spanning [u0, u1] along ``wall``, ``depth`` deep from it, 3 cm off it."""
        a, b = 0.03, 0.03 + depth
        if wall == 0:    # y = 0
            return [u0, a, z0], [u1, b, z1]
        if wall == 1:    # y = ly
            return [u0, ly - b, z0], [u1, ly - a, z1]
        if wall == 2:    # x = 0
            return [a, u0, z0], [b, u1, z1]
        return [lx - b, u0, z0], [lx - a, u1, z1]   # x = lx

    for wall in range(4):
        length = lx if wall < 2 else ly
        # walls along y leave the corners to the walls along x (furniture is <= 0.65 m deep)
        start, end = (0.05, lx - 0.05) if wall < 2 else (0.7, ly - 0.7)
        cursor = start + rng.uniform(0.0, 0.35)
        while True:
            kind = rng.choice(["cabinet", "shelf", "cylinder", "gap"], p=[0.35, 0.3, 0.2, 0.15])
            width = {"cabinet": rng.uniform(0.6, 1.2), "shelf": rng.uniform(0.7, 1.1),
                     "cylinder": rng.uniform(0.3, 0.55), "gap": rng.uniform(0.3, 0.8)}[kind]
            if cursor + width > end:
                break
            u0, u1 = cursor, cursor + width
            if kind != "gap" and blocked(wall, u0, u1):
                kind = "gap"
            if kind == "cabinet":
                depth, height = rng.uniform(0.4, 0.6), rng.uniform(0.6, 1.1)
                parts.append(_box(rng, textures, *place(u0, u1, depth, 0.0, height, wall)))
                if rng.uniform() < 0.6:   # something on top
                    w = rng.uniform(0.2, 0.4)
                    c = rng.uniform(u0 + w / 2 + 0.02, u1 - w / 2 - 0.02)
                    parts.append(_box(rng, textures, *place(c - w / 2, c + w / 2, rng.uniform(
                        0.15, depth - 0.05), height, height + rng.uniform(0.15, 0.4), wall)))
            elif kind == "shelf":
                depth, height = rng.uniform(0.3, 0.4), rng.uniform(1.5, 2.1)
                material = _material(rng, textures, (0.5, 1.2))
                t = 0.03
                boards = [(u0, u0 + t, 0.0, height), (u1 - t, u1, 0.0, height)]
                n_boards = int(rng.integers(3, 6))
                for z in np.linspace(0.05, height - t, n_boards):
                    boards.append((u0 + t, u1 - t, z, z + t))
                for b0, b1, z0, z1 in boards:
                    parts.append(Part("box", *map(np.asarray, place(b0, b1, depth, z0, z1, wall)),
                                      *material))
                parts.append(_box(rng, textures, *place(u0 + t + 1e-3, u1 - t - 1e-3, 0.01, 0.0,
                                                        height, wall)))
                for z0, z1 in zip(np.linspace(0.05, height - t, n_boards)[:-1] + t,
                                  np.linspace(0.05, height - t, n_boards)[1:]):
                    if rng.uniform() < 0.7:  # books / boxes on the board
                        w = rng.uniform(0.15, (u1 - u0) * 0.6)
                        c = rng.uniform(u0 + t + w / 2, u1 - t - w / 2)
                        parts.append(_box(rng, textures, *place(
                            c - w / 2, c + w / 2, depth * rng.uniform(0.5, 0.9), z0,
                            z0 + (z1 - z0) * rng.uniform(0.5, 0.9), wall)))
            elif kind == "cylinder":
                r = width / 2 - 0.02
                c = (u0 + u1) / 2
                xy = place(c, c, 2 * r + 0.04, 0, 0, wall)   # centre r + 0.05 off the wall
                centre = 0.5 * (np.array(xy[0]) + np.array(xy[1]))
                parts.append(_cylinder(rng, textures, centre[0], centre[1], r, 0.0,
                                       rng.uniform(0.4, 1.2)))
            cursor = u1 + rng.uniform(0.05, 0.35)
        # pictures on this wall, above the furniture line
        for _ in range(int(rng.integers(1, 3))):
            w, h = rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.7)
            c = rng.uniform(w / 2 + 0.2, length - w / 2 - 0.2)
            zc = rng.uniform(1.45, min(1.95, lz - h / 2 - 0.15))
            if blocked(wall, c - w / 2, c + w / 2):
                continue
            lo, hi = place(c - w / 2, c + w / 2, 0.015, zc - h / 2, zc + h / 2, wall)
            lo, hi = np.array(lo), np.array(hi)
            axis = 1 if wall < 2 else 0
            lo[axis] -= 0.025 * (1 if wall in (0, 2) else -1)   # from 3 cm to 0.5 cm off the wall
            hi[axis] -= 0.025 * (1 if wall in (0, 2) else -1)
            tex, tint, offset, _ = _material(rng, textures, (0.5, 1.0))
            parts.append(Part("box", lo, hi, tex, tint, offset, np.full(_SLOTS, max(w, h))))
    # a small table in the centre with something on it
    c = np.array([lx / 2, ly / 2]) + rng.uniform(-0.1, 0.1, 2)
    half, top = rng.uniform(0.2, 0.3, 2), rng.uniform(0.6, 0.8)
    table = _material(rng, textures, (0.5, 1.0))
    parts.append(Part("box", np.r_[c - half, top - 0.04], np.r_[c + half, top], *table))
    for sx in (-1, 1):
        for sy in (-1, 1):
            leg = c + np.array([sx, sy]) * (half - 0.04)
            parts.append(Part("box", np.r_[leg - 0.025, 0.0], np.r_[leg + 0.025, top - 0.04],
                              *table))
    if rng.uniform() < 0.5:
        parts.append(_cylinder(rng, textures, c[0], c[1], rng.uniform(0.06, 0.12), top,
                               top + rng.uniform(0.15, 0.35)))
    else:
        w = rng.uniform(0.1, 0.18, 2)
        parts.append(_box(rng, textures, np.r_[c - w, top], np.r_[c + w, top + rng.uniform(
            0.1, 0.3)]))
    return parts


WALL_THICKNESS = 0.2   # m, partition walls between the rooms of a building
DOOR_WIDTH = 0.9       # m
DOOR_HEIGHT = 2.1      # m
_DOOR_CLEAR = 0.3      # m of wall kept free of furniture on either side of a doorway


@dataclasses.dataclass(frozen=True)
class Building:
    """Rooms in a row along x, separated by partition walls, each pair joined by a doorway.

    Attributes:
        parts: the solids: one inward-facing shell around all rooms, the partitions (solid
            boxes with a door-sized hole) and every room's furniture.
        rooms_lo, rooms_hi: (R, 3) interior box of each room (world, m).
        doors_lo, doors_hi: (R - 1, 3) the doorway between room i and i + 1: the hole
            through the partition, from room i's +x wall to room i + 1's -x wall.
    """

    parts: list[Part]
    rooms_lo: np.ndarray
    rooms_hi: np.ndarray
    doors_lo: np.ndarray
    doors_hi: np.ndarray


def _partition(rng: np.random.Generator, textures: Textures, x0: float, x1: float,
               door_y: tuple[float, float], ly: float, lz: float) -> list[Part]:
    """Wall slab ``[x0, x1] x [0, ly] x [0, lz]`` minus the doorway ``door_y`` x [0, 2.1 m]:
    three boxes of one material (beside the door on both sides, the lintel above)."""
    material = _material(rng, textures, (1.3, 2.0))
    (y0, y1), pieces = door_y, []
    for lo, hi in (([x0, 0.0, 0.0], [x1, y0, lz]), ([x0, y1, 0.0], [x1, ly, lz]),
                   ([x0, y0, DOOR_HEIGHT], [x1, y1, lz])):
        pieces.append(Part("box", np.array(lo), np.array(hi), *material))
    return pieces


def building_layout(rng: np.random.Generator, textures: Textures, n_rooms: int,
                    room_size: tuple[float, float, float],
                    room_lengths: np.ndarray) -> Building:
    """``n_rooms`` furnished rooms (:func:`room_layout`) of ``room_lengths`` (R,) along x and
    the common depth and height of ``room_size`` (its first entry unused), partitions of
    :data:`WALL_THICKNESS` between them, a doorway in each partition at a random y; no
    furniture or picture in front of a doorway."""
    _, ly, lz = room_size
    x0 = np.concatenate([[0.0], np.cumsum(np.asarray(room_lengths) + WALL_THICKNESS)[:-1]])
    total = float(x0[-1] + room_lengths[-1])
    parts = [_shell(rng, textures, (total, ly, lz))]
    doors_y = [tuple(float(v) for v in np.array([0.0, DOOR_WIDTH]) + rng.uniform(
        1.0, ly - 1.0 - DOOR_WIDTH)) for _ in range(n_rooms - 1)]
    for i in range(n_rooms):
        lx = float(room_lengths[i])
        clear = []
        if i > 0:
            clear.append((2, doors_y[i - 1][0] - _DOOR_CLEAR, doors_y[i - 1][1] + _DOOR_CLEAR))
        if i < n_rooms - 1:
            clear.append((3, doors_y[i][0] - _DOOR_CLEAR, doors_y[i][1] + _DOOR_CLEAR))
        room = room_layout(rng, textures, (lx, ly, lz), keep_clear=tuple(clear))
        shift = np.array([x0[i], 0.0, 0.0])
        parts += [dataclasses.replace(p, lo=p.lo + shift, hi=p.hi + shift) for p in room[1:]]
        if i < n_rooms - 1:
            parts += _partition(rng, textures, x0[i] + lx, x0[i + 1], doors_y[i], ly, lz)
    rooms_lo = np.stack([[x, 0.0, 0.0] for x in x0])
    rooms_hi = np.stack([[x + lx, ly, lz] for x, lx in zip(x0, room_lengths)])
    doors_lo = np.array([[x0[i] + room_lengths[i], doors_y[i][0], 0.0]
                         for i in range(n_rooms - 1)]).reshape(-1, 3)
    doors_hi = np.array([[x0[i + 1], doors_y[i][1], DOOR_HEIGHT]
                         for i in range(n_rooms - 1)]).reshape(-1, 3)
    return Building(parts, rooms_lo, rooms_hi, doors_lo, doors_hi)


def building_lights(rng: np.random.Generator, building: Building) -> Lights:
    """Two point lights per room (:func:`room_lights` in each room's frame) and one sun."""
    per_room = [room_lights(rng, tuple(hi - lo)) for lo, hi in zip(building.rooms_lo,
                                                                   building.rooms_hi)]
    xyz = np.concatenate([l.xyz + lo for l, lo in zip(per_room, building.rooms_lo)])
    first = per_room[0]
    return Lights(xyz, np.concatenate([l.intensity for l in per_room]), first.r0,
                  first.sun_dir, first.sun, first.ambient)


@dataclasses.dataclass(frozen=True)
class RoomMesh:
    """Triangles of all parts and, per face, what shading needs.

    ``vertices`` (V, 3) float64, ``faces`` (F, 3) int32, ``normals`` (F, 3) (pointing out of the
    solid, into the room for the room box), ``texture`` (F,) int, ``tint`` (F, 3),
    ``offset`` (F, 2), ``scale`` (F,), ``u_axis`` / ``v_axis`` (F, 3) for planar mapping,
    ``cylinder`` (F,) bool, ``axis_xy`` (F, 2) and ``radius`` (F,) for cylindrical mapping.
    ``table`` (F, 15) float32 packs what :func:`shade` gathers per hit, in one lookup:
    normal (3), planar map ``u = a . (x, y, z, 1)`` (4) and ``v`` (4), tint (3), texture id (1).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    texture: np.ndarray
    tint: np.ndarray
    offset: np.ndarray
    scale: np.ndarray
    u_axis: np.ndarray
    v_axis: np.ndarray
    cylinder: np.ndarray
    axis_xy: np.ndarray
    radius: np.ndarray
    table: np.ndarray


def _uv_axes(slot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Planar mapping axes per face slot: on a wall, u = viewer's right, v = down (upright)."""
    up = np.array([0.0, 0.0, 1.0])
    u = np.zeros((len(slot), 3))
    v = np.zeros((len(slot), 3))
    for s in range(6):
        m = slot == s
        n = _DIRECTIONS[s]
        if s < 4:
            u[m] = np.cross(-n, up)
            v[m] = -up
        else:
            u[m], v[m] = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]
    return u, v


def room_mesh(parts: list[Part], cylinder_sections: int = 48) -> RoomMesh:
    """Triangulate ``parts`` (trimesh primitives) and attach per-face texture attributes."""
    import trimesh

    verts, faces, normals, fields = [], [], [], []
    n_verts = 0
    for p in parts:
        centre, ext = (p.lo + p.hi) / 2, p.hi - p.lo
        if p.kind == "cylinder":
            m = trimesh.creation.cylinder(radius=ext[0] / 2, height=ext[2],
                                          sections=cylinder_sections)
            m.apply_translation(centre)
        else:
            m = trimesh.creation.box(extents=ext)
            m.apply_translation(centre)
            if p.kind == "room":
                m.invert()
        fn = np.asarray(m.face_normals)
        slot = np.argmax(fn @ _DIRECTIONS.T, axis=1)
        is_cyl = np.zeros(len(fn), bool)
        if p.kind == "cylinder":
            is_cyl = np.abs(fn[:, 2]) < 0.5
            slot[is_cyl] = _CYL_SLOT
        verts.append(np.asarray(m.vertices))
        faces.append(np.asarray(m.faces) + n_verts)
        n_verts += len(m.vertices)
        normals.append(fn)
        fields.append((p.texture[slot], p.tint[slot], p.offset[slot], p.scale[slot], slot,
                       is_cyl, np.broadcast_to(centre[:2], (len(fn), 2)),
                       np.full(len(fn), ext[0] / 2)))
    tex, tint, offset, scale, slot, is_cyl, axis_xy, radius = (np.concatenate(f) for f in
                                                               zip(*fields))
    u_axis, v_axis = _uv_axes(slot)
    normals = np.concatenate(normals)
    table = np.concatenate([normals, u_axis / scale[:, None], offset[:, :1],
                            v_axis / scale[:, None], offset[:, 1:], tint, tex[:, None]], 1)
    return RoomMesh(np.concatenate(verts), np.concatenate(faces).astype(np.int32),
                    normals, tex.astype(np.int32), tint.astype(np.float32),
                    offset.astype(np.float32), scale.astype(np.float32), u_axis, v_axis, is_cyl,
                    axis_xy, radius, table.astype(np.float32))


@dataclasses.dataclass(frozen=True)
class Lights:
    """Point lights ``xyz`` (L, 3) with ``intensity`` (L,), falloff radius ``r0`` (m), and a
    directional light ``sun_dir`` (3,) (unit, towards the light) of ``sun`` intensity."""

    xyz: np.ndarray
    intensity: np.ndarray
    r0: float
    sun_dir: np.ndarray
    sun: float
    ambient: float


def room_lights(rng: np.random.Generator, size: tuple[float, float, float]) -> Lights:
    lx, ly, lz = size
    xyz = np.stack([rng.uniform(0.25, 0.75, 2) * lx, rng.uniform(0.25, 0.75, 2) * ly,
                    np.full(2, lz - 0.3)], 1)
    sun = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.3, 0.8)])
    return Lights(xyz, rng.uniform(0.5, 0.7, 2), 2.5, sun / np.linalg.norm(sun),
                  0.25, 0.35)


def _sample_bilinear(tiles: np.ndarray, tex: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear lookup in mirror-tiled photos: ``tiles`` (T, P, P, 3) uint8 with P a power of
    two, ``tex`` (N,) photo ids, ``uv`` (N, 2) in photo widths (P / 2 texels) -> (N, 3) float32
    in [0, 1]."""
    t, p = tiles.shape[0], tiles.shape[1]
    flat = tiles.reshape(t * p * p, 3)
    xy = uv * np.float32(p // 2) - np.float32(0.5)
    i0 = np.floor(xy)
    frac = xy - i0
    i0 = i0.astype(np.int64)
    mask = p - 1
    x0, y0 = i0[:, 0] & mask, i0[:, 1] & mask
    x1, y1 = (x0 + 1) & mask, (y0 + 1) & mask
    base = tex * (p * p)
    r0, r1 = base + y0 * p, base + y1 * p
    fx, fy = frac[:, :1], frac[:, 1:]
    c00 = flat[r0 + x0].astype(np.float32)
    c01 = flat[r0 + x1].astype(np.float32)
    c10 = flat[r1 + x0].astype(np.float32)
    c11 = flat[r1 + x1].astype(np.float32)
    top = c00 + (c01 - c00) * fx
    bot = c10 + (c11 - c10) * fx
    top += (bot - top) * fy
    top *= np.float32(1.0 / 255.0)
    return top


def shade(mesh: RoomMesh, textures: Textures, lights: Lights, face: np.ndarray,
          xyz_world: np.ndarray, dirs_world: np.ndarray) -> np.ndarray:
    """Lambertian colour of hits: ``face`` (N,) ids, ``xyz_world`` (N, 3) points, ``dirs_world``
    (N, 3) ray directions (float32) -> (N, 3) float32 RGB in [0, 1]."""
    attrs = mesh.table[face]                                     # (N, 15)
    n = attrs[:, 0:3]
    xyz = xyz_world.astype(np.float32)
    uv = np.empty((len(face), 2), np.float32)
    uv[:, 0] = np.einsum("ij,ij->i", xyz, attrs[:, 3:6]) + attrs[:, 6]
    uv[:, 1] = np.einsum("ij,ij->i", xyz, attrs[:, 7:10]) + attrs[:, 10]
    cyl = mesh.cylinder[face]
    if cyl.any():
        fc = face[cyl]
        rel = xyz[cyl, :2] - mesh.axis_xy[fc]
        uv[cyl, 0] = (np.arctan2(rel[:, 1], rel[:, 0]) * mesh.radius[fc] / mesh.scale[fc]
                      + mesh.offset[fc, 0])
        uv[cyl, 1] = -xyz[cyl, 2] / mesh.scale[fc] + mesh.offset[fc, 1]
        n = n.copy()
        n[cyl] = np.c_[rel / np.linalg.norm(rel, axis=1, keepdims=True), np.zeros(len(rel))]
    albedo = _sample_bilinear(textures.images, attrs[:, 14].astype(np.int64), uv)
    albedo *= attrs[:, 11:14]
    # face the viewer (a thin board or a cap seen from behind)
    n = n * -np.sign(np.einsum("ij,ij->i", n, dirs_world.astype(np.float32)) + 1e-12)[:, None]
    irr = np.float32(lights.ambient) + np.float32(lights.sun) * np.clip(
        n @ lights.sun_dir.astype(np.float32), 0.0, None)
    for xyz_l, inten in zip(lights.xyz.astype(np.float32), lights.intensity):
        to = xyz_l - xyz
        d2 = np.einsum("ij,ij->i", to, to)
        cos = np.einsum("ij,ij->i", n, to) / np.sqrt(d2)
        irr += np.float32(inten) * np.clip(cos, 0.0, None) / (1.0 + d2 / np.float32(lights.r0**2))
    albedo *= irr[:, None]
    return np.clip(albedo, 0.0, 1.0, out=albedo)
