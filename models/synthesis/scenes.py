"""Procedural street scenes on the SemanticKITTI SSC grid (docs/method.md, "Grid and files", "Label map").

A scene is a uint8 train-id grid ``[256, 256, 32]`` (x forward, y left, z up; 0.2 m voxels) in the
v1.1 z convention: the sensor sits at voxel (0, 128, 10), i.e. 0 m, and the road is the voxel layer
z = 0 (-2.0..-1.8 m; sidewalks and kerbs one layer higher). The HDL-64E on the KITTI car is 1.73 m
above the road; a voxel surface is hit at its top face, so the road's top face at -1.8 m gives the
near-range sweep profile of the real frames (with the road at layer 1 the lowest beams would hit the
ground 0.3 m early and the 2-4 m ring would hold about 3x the real count; see docs/synthesis.md).

The street runs along x through the sensor position with lanes, optional median and parking strips,
raised sidewalks, buildings / fences / yards / parks along both sides, an optional cross street,
trees (trunk + canopy), poles and traffic signs, parked and moving cars, trucks, other vehicles,
two-wheelers and people. Every object rests on the ground surface (gravity-consistent layout).

Everything is drawn from one ``numpy.random.Generator``: the same generator state gives the same scene.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from models.semkitti import GRID_SHAPE

# train ids (docs/method.md, "Label map")
EMPTY, CAR, BICYCLE, MOTORCYCLE, TRUCK, OTHER_VEHICLE, PERSON, BICYCLIST, MOTORCYCLIST = range(9)
ROAD, PARKING, SIDEWALK, OTHER_GROUND, BUILDING, FENCE, VEGETATION, TRUNK, TERRAIN, POLE, TRAFFIC_SIGN = range(9, 20)

GROUND_CLASSES: tuple[int, ...] = (ROAD, PARKING, SIDEWALK, OTHER_GROUND, TERRAIN)
DRIVABLE_CLASSES: tuple[int, ...] = (ROAD, PARKING)
ROAD_Z: int = 0  # voxel layer of the road surface (v1.1 convention)
SENSOR_Y: int = 128
EGO_RADIUS_VOX: float = 14.0  # 2.8 m: the KITTI car around its roof-mounted LiDAR


@dataclasses.dataclass
class SceneConfig:
    """Knobs of the procedural generator (voxel units unless named otherwise)."""

    road_width: tuple[int, int] = (34, 60)
    sidewalk_width: tuple[int, int] = (8, 20)
    parking_strip_prob: float = 0.45
    median_prob: float = 0.25
    cross_street_prob: float = 0.35
    tree_row_prob: float = 0.8
    max_curvature_shift: int = 14  # lateral drift of the road centre over the 51.2 m, in voxels
    max_rise: float = 4.0  # road grade: rise of the ground over the 51.2 m, in voxels
    # Trees: bare trunk above its ground [lo, hi) and the crown's vertical semi-axis (voxels). A crown
    # starts 0.4 semi-axes below the trunk top, so crown bases lie 3.5-5.4 m above the ground (street
    # trees are pruned for traffic clearance). Until commit "realism: higher, flatter tree crowns" the
    # defaults were (16, 24) and (5, 8): crowns from 2.6 m (see docs/synthesis.md, Realism).
    trunk_height: tuple[int, int] = (20, 28)
    crown_half_height: tuple[float, float] = (3.0, 6.0)


class _Canvas:
    """The label grid plus a ground-top height map ``top`` [X, Y] int (z of the top ground voxel, -1 if none)."""

    def __init__(self, rng: np.random.Generator, config: SceneConfig):
        self.config = config
        self.labels = np.zeros(GRID_SHAPE, dtype=np.uint8)
        self.top = np.full(GRID_SHAPE[:2], -1, dtype=np.int16)
        self.rng = rng
        # the road grade: how many voxels the ground has risen at each x (0 at the sensor)
        self.rise = np.zeros(GRID_SHAPE[0], dtype=np.int64)
        # the recording car's own space (nothing stands within EGO_RADIUS_VOX of the sensor column)
        gx, gy = np.meshgrid(np.arange(GRID_SHAPE[0]) + 0.5, np.arange(GRID_SHAPE[1]) + 0.5 - SENSOR_Y, indexing="ij")
        self.ego_zone = np.hypot(gx, gy) < EGO_RADIUS_VOX

    def base(self, x) -> int | np.ndarray:
        """z of the ground layer at x (road level)."""
        return ROAD_Z + self.rise[np.clip(np.asarray(x, dtype=np.int64), 0, GRID_SHAPE[0] - 1)]

    # -- ground --------------------------------------------------------------------------------
    def ground(self, mask: np.ndarray, cls: int, height: int = 0) -> None:
        """Lay ground ``cls`` on the 2D ``mask`` [X, Y]: layer ROAD_Z, plus ``height`` raised layers."""
        xs, ys = np.nonzero(mask)
        z0 = self.base(xs)
        for dz in range(int(self.rise.max()) + 2):  # ground is at most two layers: replace what was there
            self.labels[xs, ys, dz] = np.where(
                np.isin(self.labels[xs, ys, dz], GROUND_CLASSES), EMPTY, self.labels[xs, ys, dz]
            )
        for dz in range(height + 1):
            self.labels[xs, ys, z0 + dz] = cls
        self.top[xs, ys] = z0 + height

    # -- solids --------------------------------------------------------------------------------
    def _above_ground(self, x0, x1, y0, y1, z0, z1) -> np.ndarray:
        """bool [x1-x0, y1-y0, z1-z0]: voxels above their column's ground (nothing is drawn into or
        under the ground, nor where there is no ground: building interiors are never observed)."""
        top = self.top[x0:x1, y0:y1, None]
        return (np.arange(z0, z1)[None, None, :] > top) & (top >= 0)

    def box(self, x0, x1, y0, y1, z0, z1, cls: int, *, overwrite: bool = False, keep: float = 1.0) -> None:
        """Fill [x0,x1) x [y0,y1) x [z0,z1) (clipped to the grid) with ``cls``; only empty voxels
        unless ``overwrite``; ``keep`` < 1 drops voxels at random (foliage)."""
        x0, x1 = max(int(x0), 0), min(int(x1), GRID_SHAPE[0])
        y0, y1 = max(int(y0), 0), min(int(y1), GRID_SHAPE[1])
        z0, z1 = max(int(z0), 0), min(int(z1), GRID_SHAPE[2])
        if x0 >= x1 or y0 >= y1 or z0 >= z1:
            return
        view = self.labels[x0:x1, y0:y1, z0:z1]
        sel = np.ones(view.shape, dtype=bool) if overwrite else view == EMPTY
        sel &= self._above_ground(x0, x1, y0, y1, z0, z1)
        if keep < 1.0:
            sel &= self.rng.random(view.shape) < keep
        view[sel] = cls

    def ellipsoid(self, cx, cy, cz, rx, ry, rz, cls: int, keep: float = 1.0) -> None:
        x0, x1 = int(np.floor(cx - rx)), int(np.ceil(cx + rx)) + 1
        y0, y1 = int(np.floor(cy - ry)), int(np.ceil(cy + ry)) + 1
        z0, z1 = int(np.floor(cz - rz)), int(np.ceil(cz + rz)) + 1
        x0c, x1c = max(x0, 0), min(x1, GRID_SHAPE[0])
        y0c, y1c = max(y0, 0), min(y1, GRID_SHAPE[1])
        z0c, z1c = max(z0, 0), min(z1, GRID_SHAPE[2])
        if x0c >= x1c or y0c >= y1c or z0c >= z1c:
            return
        gx, gy, gz = np.meshgrid(
            np.arange(x0c, x1c) + 0.5 - cx,
            np.arange(y0c, y1c) + 0.5 - cy,
            np.arange(z0c, z1c) + 0.5 - cz,
            indexing="ij",
        )
        inside = (gx / rx) ** 2 + (gy / ry) ** 2 + (gz / rz) ** 2 <= 1.0
        view = self.labels[x0c:x1c, y0c:y1c, z0c:z1c]
        sel = inside & (view == EMPTY) & self._above_ground(x0c, x1c, y0c, y1c, z0c, z1c)
        if keep < 1.0:
            sel &= self.rng.random(view.shape) < keep
        view[sel] = cls

    def place(self, template: np.ndarray, x: int, y: int, *, allowed_ground: tuple[int, ...] | None = None) -> bool:
        """Put ``template`` (uint8 [a, b, c], 0 = transparent) with its min corner at (x, y), resting on
        the highest ground voxel of its footprint. Returns False (and changes nothing) when it would
        leave the grid, overlap anything, or stand on ground outside ``allowed_ground``."""
        a, b, c = template.shape
        if x < 0 or y < 0 or x + a > GRID_SHAPE[0] or y + b > GRID_SHAPE[1]:
            return False
        foot = self.top[x : x + a, y : y + b]
        if (foot < 0).any() or self.ego_zone[x : x + a, y : y + b].any():
            return False
        if allowed_ground is not None:
            ground_cls = self.labels[x : x + a, y : y + b][np.arange(a)[:, None], np.arange(b)[None, :], foot]
            if not np.isin(ground_cls, allowed_ground).all():
                return False
        z = int(foot.max()) + 1
        if z + c > GRID_SHAPE[2]:
            return False
        view = self.labels[x : x + a, y : y + b, z : z + c]
        solid = template > 0
        if (view[solid] != EMPTY).any():
            return False
        # the object rests on the highest ground of its footprint; where the footprint spans a kerb or
        # a step of the road grade, that ground must lie under the object's lowest layer (its wheels,
        # feet), else it would float (the gravity filter's rule: some voxel rests on the ground)
        if not (solid[:, :, 0] & (foot == z - 1)).any():
            return False
        view[solid] = template[solid]
        return True


# ---------------------------------------------------------------------------------------------
# Object templates (x = length axis); returned arrays are uint8 train ids, 0 = transparent.


def car_template(rng: np.random.Generator) -> np.ndarray:
    length, width, height = int(rng.integers(19, 24)), int(rng.integers(8, 10)), int(rng.integers(7, 9))
    t = np.zeros((length, width, height), np.uint8)
    t[:, :, 1:4] = CAR
    t[[0, -1]][:, [0, -1]] = 0
    for wx in (2, length - 4):  # wheels
        t[wx : wx + 3, 0, 0] = CAR
        t[wx : wx + 3, -1, 0] = CAR
    c0, c1 = int(0.25 * length), int(0.8 * length)
    t[c0:c1, 1:-1, 4:height] = CAR
    return t


def truck_template(rng: np.random.Generator) -> np.ndarray:
    length, width, height = int(rng.integers(32, 48)), int(rng.integers(11, 13)), int(rng.integers(15, 19))
    t = np.zeros((length, width, height), np.uint8)
    t[:, :, 1:4] = TRUCK
    t[:, 0, 0] = t[:, -1, 0] = 0
    for wx in (2, length - 5, length - 9):
        t[wx : wx + 3, 0, 0] = TRUCK
        t[wx : wx + 3, -1, 0] = TRUCK
    cab = 9
    t[length - cab :, :, 4 : height - 3] = TRUCK  # cab at the front (+x end)
    t[: length - cab - 1, :, 4:height] = TRUCK  # cargo box
    t[2 : length - cab - 3, 2:-2, 5 : height - 2] = 0  # a box seen from outside: its inside is never observed
    return t


def other_vehicle_template(rng: np.random.Generator) -> np.ndarray:
    if rng.random() < 0.5:  # bus / tram-like
        length, width, height = int(rng.integers(40, 60)), 12, int(rng.integers(14, 17))
    else:  # van / trailer
        length, width, height = int(rng.integers(24, 32)), int(rng.integers(9, 11)), int(rng.integers(10, 13))
    t = np.zeros((length, width, height), np.uint8)
    t[:, :, 1:] = OTHER_VEHICLE
    t[2:-2, 2:-2, 3:-2] = 0  # seen from outside only: the inside is never observed
    for wx in (3, length - 6):
        t[wx : wx + 3, 0, 0] = OTHER_VEHICLE
        t[wx : wx + 3, -1, 0] = OTHER_VEHICLE
    return t


def _two_wheeler(length: int, height: int, width: int, cls: int, full: bool) -> np.ndarray:
    t = np.zeros((length, width, height), np.uint8)
    mid = width // 2
    r = height // 2 - 1
    for cx in (r, length - 1 - r):  # wheels in the x-z plane
        for x in range(length):
            for z in range(height):
                d = np.hypot(x - cx, z - r)
                if (r - 0.9 <= d <= r + 0.5) or (full and d <= r):
                    t[x, mid, z] = cls
    t[r : length - r, mid, r : r + 2] = cls  # frame
    t[length - r - 1, :, height - 1] = cls  # handlebar
    t[length - r - 1, mid, r:height] = cls  # stem
    t[r + 1 : r + 3, mid, height - 1] = cls  # saddle
    t[r + 1, mid, r:height] = cls  # seat post
    return t


def bicycle_template(rng: np.random.Generator, cls: int = BICYCLE) -> np.ndarray:
    return _two_wheeler(int(rng.integers(8, 10)), 5, 3, cls, full=False)


def motorcycle_template(rng: np.random.Generator, cls: int = MOTORCYCLE) -> np.ndarray:
    t = _two_wheeler(int(rng.integers(10, 12)), 6, 4, cls, full=True)
    t[3:-3, 1:3, 2:5] = cls  # engine and tank
    return t


def person_template(rng: np.random.Generator, cls: int = PERSON) -> np.ndarray:
    height = int(rng.integers(8, 10))
    t = np.zeros((3, 3, height), np.uint8)
    t[1, 0, : height // 2] = cls  # legs
    t[1, 2, : height // 2] = cls
    t[:, :, height // 2 : height - 2] = cls  # torso
    t[[0, 2], 0, height // 2 : height - 2] = 0
    t[1, 1, height - 2 :] = cls  # head
    return t


def rider_template(rng: np.random.Generator, cls: int) -> np.ndarray:
    """Bicyclist / motorcyclist: the vehicle and its rider, labelled as the rider class."""
    vehicle = bicycle_template(rng, cls) if cls == BICYCLIST else motorcycle_template(rng, cls)
    length, width, height = vehicle.shape
    rider_h = 5
    t = np.zeros((length, max(width, 3), height + rider_h), np.uint8)
    t[:, :width, :height] = vehicle
    x0 = length // 2 - 2
    t[x0 : x0 + 3, : min(3, t.shape[1]), height - 2 : height + rider_h - 1] = cls  # torso over the saddle
    t[x0 + 1, 1, height + rider_h - 1] = cls  # head
    return t


def orient(template: np.ndarray, along_y: bool) -> np.ndarray:
    return np.ascontiguousarray(np.rot90(template, 1, axes=(0, 1))) if along_y else template


# ---------------------------------------------------------------------------------------------


def _segments(rng: np.random.Generator, length: int, lo: int, hi: int) -> list[tuple[int, int]]:
    out, x = [], 0
    while x < length:
        n = int(rng.integers(lo, hi))
        out.append((x, min(x + n, length)))
        x += n
    return out


@dataclasses.dataclass
class Street:
    """A scene and the road the recording car drives along: ``labels`` uint8 train ids
    ``[256, 256, 32]``; ``ego_y`` float [X] the y voxel coordinate of the ego lane's centre line at
    each x (the sensor's own y at x = 0); ``ground_z`` int [X] the road layer at each x."""

    labels: np.ndarray
    ego_y: np.ndarray
    ground_z: np.ndarray


def generate_scene(rng: np.random.Generator, config: SceneConfig | None = None) -> np.ndarray:
    """Draw one street scene -> uint8 train ids ``[256, 256, 32]`` (v1.1 z convention)."""
    return generate_street(rng, config).labels


def generate_street(rng: np.random.Generator, config: SceneConfig | None = None) -> Street:
    """Draw one street scene with its ego path -> :class:`Street` (the same draws as
    :func:`generate_scene`: the labels are identical for the same generator state)."""
    cfg = config or SceneConfig()
    cv = _Canvas(rng, cfg)
    nx, ny, nz = GRID_SHAPE
    xs = np.arange(nx)

    # -- the street along x: centre line may drift (a gentle curve); the sensor is in a lane ----
    width = int(rng.integers(*cfg.road_width))
    shift = rng.uniform(-cfg.max_curvature_shift, cfg.max_curvature_shift)
    drift = np.round(shift * (xs / nx) ** 2).astype(int)
    sensor_offset = int(rng.integers(-(width // 2) + 15, (width // 2) - 14))  # >= 3 m from the kerb
    centre = SENSOR_Y - sensor_offset + drift  # road centre per x
    road_lo, road_hi = centre - width // 2, centre + (width - width // 2)
    yy = np.arange(ny)[None, :]
    road = (yy >= road_lo[:, None]) & (yy < road_hi[:, None])

    # a rising road grade (0..cfg.max_rise voxels over the 51.2 m, as in the real frames)
    rise_end = rng.uniform(0.0, cfg.max_rise)
    cv.rise = np.floor(rise_end * xs / nx + rng.uniform(0, 1)).astype(np.int64)
    cv.rise -= cv.rise[0]
    # everything starts as terrain; street parts overwrite it
    cv.ground(np.ones((nx, ny), bool), TERRAIN)
    bumps = rng.random((nx // 8, ny // 8)) < 0.1
    bump_mask = np.kron(bumps, np.ones((8, 8), bool))[:nx, :ny]
    cv.ground(bump_mask, TERRAIN, height=1)

    side_info = {}
    for side in (+1, -1):
        edge = road_hi if side > 0 else road_lo - 1  # first y beyond the road on this side
        off = 0
        parking_w = int(rng.integers(10, 14)) if rng.random() < cfg.parking_strip_prob else 0
        walk_w = int(rng.integers(*cfg.sidewalk_width))

        def band(a, b, edge=edge, side=side):  # bind this side (no late binding)
            lo = np.minimum(edge + side * a, edge + side * (b - 1))
            hi = np.maximum(edge + side * a, edge + side * (b - 1))
            return (yy >= lo[:, None]) & (yy <= hi[:, None])

        if parking_w:
            cv.ground(band(0, parking_w), PARKING)
            off = parking_w
        cv.ground(band(off, off + walk_w), SIDEWALK, height=1)
        side_info[side] = dict(
            edge=edge, parking=(0, parking_w), walk=(off, off + walk_w), back=off + walk_w, band=band
        )

    cv.ground(road, ROAD)

    # -- median island of other-ground, sometimes with a hedge -------------------------------
    mw = int(rng.integers(4, 9))
    # a median only where it leaves the ego lane free (the car follows the road: y = 128 + drift)
    if rng.random() < cfg.median_prob and width >= 40 and abs(sensor_offset) >= mw // 2 + 9:
        median = (yy >= (centre - mw // 2)[:, None]) & (yy < (centre + mw - mw // 2)[:, None])
        x0 = int(rng.integers(0, 60))
        median[:x0] = False
        cv.ground(median, OTHER_GROUND, height=1)

    # -- cross street ---------------------------------------------------------------------------
    cross = None
    if rng.random() < cfg.cross_street_prob:
        cx0 = int(rng.integers(60, 180))
        cw = int(rng.integers(30, 50))
        cross = (cx0, cx0 + cw)
        m = np.zeros((nx, ny), bool)
        m[cx0 - 10 : cx0 + cw + 10] = True
        m &= ~road
        cv.ground(m, SIDEWALK, height=1)
        m2 = np.zeros((nx, ny), bool)
        m2[cx0 : cx0 + cw] = True
        cv.ground(m2, ROAD)

    def in_cross(x0, x1):
        return cross is not None and x1 > cross[0] - 10 and x0 < cross[1] + 10

    # -- roadside zones -----------------------------------------------------------------------
    for side, info in side_info.items():
        band = info["band"]
        back = info["back"]
        for x0, x1 in _segments(rng, nx, 30, 90):
            if in_cross(x0, x1):
                continue
            kind = rng.choice(
                ["building", "yard", "park", "lot", "plaza", "open"], p=[0.27, 0.25, 0.22, 0.05, 0.03, 0.18]
            )
            setback = int(rng.integers(0, 25))
            sl = slice(x0, x1)
            mask = np.zeros((nx, ny), bool)
            mask[sl] = band(back, 400)[sl]
            if kind == "plaza":
                cv.ground(mask, OTHER_GROUND)
                for _ in range(int(rng.integers(1, 4))):
                    px, py = int(rng.integers(x0, x1)), int(info["edge"][x0] + side * (back + rng.integers(4, 30)))
                    cv.place(person_template(rng), px, py)
                continue
            if kind == "open":  # a field: terrain with a few low bushes
                for _ in range(int(rng.integers(0, 4))):
                    bx = int(rng.integers(x0, x1))
                    by = int(info["edge"][bx] + side * (back + rng.integers(3, 60)))
                    if 0 <= by < ny:
                        r = rng.uniform(3, 7)
                        cv.ellipsoid(
                            bx,
                            by,
                            cv.base(bx) + 1,
                            r,
                            r * rng.uniform(0.7, 1.3),
                            rng.uniform(2, 4),
                            VEGETATION,
                            keep=0.85,
                        )
                continue
            if kind == "lot":
                cv.ground(mask, PARKING)
                for px in range(x0 + 2, x1 - 10, 11):
                    if rng.random() < 0.6:
                        py = int(info["edge"][px] + side * (back + rng.integers(3, 8)))
                        cv.place(orient(car_template(rng), True), px, py if side > 0 else py - 20)
                continue
            front = np.zeros((nx, ny), bool)
            front[sl] = band(back, back + setback)[sl]
            if setback and rng.random() < 0.12:
                cv.ground(front, OTHER_GROUND)  # driveway / forecourt
            if kind == "building":
                height = int(rng.integers(10, 24))
                depth = int(rng.integers(2, 4))
                for x in range(x0, x1):
                    fy = int(info["edge"][x] + side * (back + setback))
                    ylo, yhi = (fy, fy + side * depth) if side > 0 else (fy + side * depth + 1, fy + 1)
                    ylo, yhi = min(ylo, yhi), max(ylo, yhi)
                    ys_ = np.arange(max(ylo, 0), max(yhi, 0))
                    if ys_.size:  # the facade stands on the ground of each column
                        t = cv.top[x, ys_].astype(np.int64)
                        z_lo = np.where(t >= 0, t + 1, cv.base(x))[:, None]
                        zz = np.arange(nz)[None, :]
                        wall = (zz >= z_lo) & (zz < cv.base(x) + height)
                        yi, zi = np.nonzero(wall)
                        cv.labels[x, ys_[yi], zi] = BUILDING
                    # the interior behind the facade is unobserved: no ground, no label
                    far = slice(yhi, ny) if side > 0 else slice(0, max(ylo, 0))
                    cv.labels[x, far, :] = EMPTY
                    cv.top[x, far] = -1
                wall_depth = int(rng.integers(12, 30))  # the observed part of a side wall: 2.4-6 m
                for xe in (x0, x1 - 1):  # side walls
                    fy = int(info["edge"][xe] + side * (back + setback))
                    far = slice(fy, fy + wall_depth) if side > 0 else slice(max(fy + 1 - wall_depth, 0), fy + 1)
                    cv.labels[xe, far, cv.base(xe) : min(cv.base(xe) + height, nz)] = BUILDING
                continue
            # yard / park: terrain with bushes, trees, often a fence at the front
            if kind == "yard" or rng.random() < 0.6:
                fence_h = int(rng.integers(5, 10))
                for x in range(x0, x1):
                    fy = int(info["edge"][x] + side * (back + setback))
                    if 0 <= fy < ny:
                        z0 = int(cv.top[x, fy]) + 1
                        cv.labels[x, fy, z0 : z0 + fence_h] = FENCE
                for xe in (x0, x1 - 1):  # side fences between plots
                    fy = int(info["edge"][xe] + side * (back + setback))
                    ylo, yhi = sorted((fy, fy + side * int(rng.integers(15, 45))))
                    for yy_ in range(max(ylo, 0), min(yhi, ny)):
                        if cv.top[xe, yy_] >= 0:
                            z0 = int(cv.top[xe, yy_]) + 1
                            sel = cv.labels[xe, yy_, z0 : z0 + fence_h] == EMPTY
                            cv.labels[xe, yy_, z0 : z0 + fence_h][sel] = FENCE
            n_bush = int(rng.integers(3, 10 if kind == "park" else 6))
            for _ in range(n_bush):
                bx = int(rng.integers(x0, x1))
                by = int(info["edge"][bx] + side * (back + setback + rng.integers(6, 60)))
                if 0 <= by < ny:
                    r = rng.uniform(4, 10)
                    cv.ellipsoid(
                        bx,
                        by,
                        cv.base(bx) + rng.uniform(1, 3),
                        r,
                        r * rng.uniform(0.7, 1.3),
                        rng.uniform(3, 6),
                        VEGETATION,
                        keep=0.85,
                    )
            if kind == "yard" and rng.random() < 0.35:  # a house behind the yard
                hy = int(info["edge"][x0] + side * (back + setback + rng.integers(20, 40)))
                hx0, hx1 = x0 + 3, x1 - 3
                hh = int(rng.integers(14, 28))
                if side > 0:
                    cv.box(hx0, hx1, hy, hy + 2, cv.base(hx0), cv.base(hx0) + hh, BUILDING, overwrite=True)
                else:
                    cv.box(hx0, hx1, hy - 1, hy + 1, cv.base(hx0), cv.base(hx0) + hh, BUILDING, overwrite=True)
            n_tree = int(rng.integers(0, 4 if kind == "park" else 2))
            for _ in range(n_tree):
                tx = int(rng.integers(x0, x1))
                ty = int(info["edge"][tx] + side * (back + setback + rng.integers(4, 40)))
                _tree(cv, tx, ty)
            # hedge along the sidewalk edge
            if rng.random() < 0.4:
                hh = int(rng.integers(4, 8))
                for x in range(x0, x1):
                    hy = int(info["edge"][x] + side * (back + setback + 1))
                    if 0 <= hy < ny and 0 <= hy + side * 3 < ny:
                        ylo, yhi = sorted((hy, hy + side * 3))
                        cv.box(x, x + 1, ylo, yhi + 1, cv.top[x, hy] + 1, cv.top[x, hy] + 1 + hh, VEGETATION, keep=0.9)

    # -- street furniture on the sidewalks: tree rows, poles, signs ---------------------------
    for side, info in side_info.items():
        w0, w1 = info["walk"]
        if rng.random() < cfg.tree_row_prob:
            spacing = int(rng.integers(22, 50))
            for tx in range(int(rng.integers(0, spacing)), nx, spacing):
                if in_cross(tx, tx + 1) or rng.random() < 0.15:
                    continue
                ty = int(info["edge"][tx] + side * (w0 + 3))
                _tree(cv, tx, ty)
        spacing = int(rng.integers(25, 70))
        for px in range(int(rng.integers(0, spacing)), nx, spacing):
            py = int(info["edge"][px] + side * (w0 + 1))
            _pole(cv, px, py, sign=rng.random() < 0.45)
    if cross is not None:  # signs at the junction
        for side, info in side_info.items():
            px = cross[0] - 3
            _pole(cv, px, int(info["edge"][px] + side * (info["walk"][0] + 1)), sign=True)

    # -- vehicles -----------------------------------------------------------------------------
    for side, info in side_info.items():
        p1 = info["parking"][1]
        x = int(rng.integers(0, 20))
        parked_prob = 0.85 if p1 else 0.6
        while x < nx - 20:
            tmpl = car_template(rng) if rng.random() > 0.03 else other_vehicle_template(rng)
            w = tmpl.shape[1]
            edge = int(info["edge"][x])
            if rng.random() < parked_prob and not in_cross(x, x + tmpl.shape[0]):
                if p1:  # inside the parking strip
                    y = edge + (p1 - w) // 2 if side > 0 else edge - (p1 - w) // 2 - w + 1
                else:  # at the kerb, on the road
                    y = edge - w - 1 if side > 0 else edge + 2
                cv.place(tmpl, x, y, allowed_ground=DRIVABLE_CLASSES)
            x += tmpl.shape[0] + int(rng.integers(2, 12))
    if rng.random() < 0.5:  # the car ahead in the ego lane
        tmpl = car_template(rng)
        x = int(rng.integers(35, 110))
        cv.place(
            tmpl, x, int(centre[x] + sensor_offset + drift[x] * 0 - tmpl.shape[1] // 2), allowed_ground=DRIVABLE_CLASSES
        )
    n_moving = int(rng.integers(0, 5))
    for _ in range(n_moving):
        r = rng.random()
        tmpl = truck_template(rng) if r < 0.03 else other_vehicle_template(rng) if r < 0.06 else car_template(rng)
        x = int(rng.integers(8, nx - tmpl.shape[0]))
        lane_c = int(centre[x] + rng.uniform(-width / 2 + 8, width / 2 - 8))
        if abs(lane_c - SENSOR_Y) < 8 and x < 30:
            continue  # keep the ego car's own space free
        cv.place(tmpl, x, lane_c - tmpl.shape[1] // 2, allowed_ground=DRIVABLE_CLASSES)
    if rng.random() < 0.2:  # a parked truck at the kerb
        tmpl = truck_template(rng)
        side = int(rng.choice([1, -1]))
        x = int(rng.integers(20, nx - tmpl.shape[0]))
        edge = side_info[side]["edge"][x]
        y = int(edge) - tmpl.shape[1] - 1 if side > 0 else int(edge) + 2
        cv.place(tmpl, x, y, allowed_ground=DRIVABLE_CLASSES)
    if rng.random() < 0.2:
        tmpl = other_vehicle_template(rng)
        x = int(rng.integers(20, nx - tmpl.shape[0]))
        lane_c = int(centre[x] + rng.uniform(-width / 2 + 8, width / 2 - 8))
        cv.place(tmpl, x, lane_c - tmpl.shape[1] // 2, allowed_ground=DRIVABLE_CLASSES)

    # -- two-wheelers and people --------------------------------------------------------------
    def on_walk(side, n, make, tries=12):
        info = side_info[side]
        for _ in range(n):
            for _ in range(tries):
                x = int(rng.integers(0, nx - 12))
                tmpl = orient(make(), along_y=rng.random() < 0.3)
                y = int(info["edge"][x] + side * rng.integers(info["walk"][0] + 1, info["walk"][1]))
                if cv.place(tmpl, x, y, allowed_ground=(SIDEWALK, OTHER_GROUND, PARKING)):
                    break

    def on_road(n, make, tries=12):
        for _ in range(n):
            for _ in range(tries):
                tmpl = make()
                x = int(rng.integers(6, nx - tmpl.shape[0]))
                y = int(centre[x] + rng.uniform(-width / 2 + 2, width / 2 - 4))
                if abs(y - SENSOR_Y) < 6 and x < 25:
                    continue
                if cv.place(tmpl, x, y, allowed_ground=DRIVABLE_CLASSES):
                    break

    for side in (1, -1):
        on_walk(side, int(rng.integers(0, 5)), lambda: person_template(rng))
        if rng.random() < 0.45:
            on_walk(side, int(rng.integers(1, 4)), lambda: bicycle_template(rng))
        if rng.random() < 0.3:
            on_walk(side, 1, lambda: motorcycle_template(rng))
    if rng.random() < 0.5:
        on_road(int(rng.integers(1, 3)), lambda: rider_template(rng, BICYCLIST))
    if rng.random() < 0.4:
        on_road(int(rng.integers(1, 3)), lambda: rider_template(rng, MOTORCYCLIST))
    if rng.random() < 0.3:
        on_road(int(rng.integers(1, 3)), lambda: person_template(rng))  # crossing the street
    # the ego lane follows the road's drift from the sensor's own position (y = 128 at x = 0)
    ego_y = (SENSOR_Y + drift).astype(np.float64)
    return Street(labels=cv.labels, ego_y=ego_y, ground_z=cv.base(xs).astype(np.int64))


def _tree(cv: _Canvas, x: int, y: int) -> None:
    rng = cv.rng
    nx, ny, nz = GRID_SHAPE
    if (
        not (0 <= x < nx and 0 <= y < ny)
        or cv.top[x, y] < 0
        or cv.ego_zone[max(x - 12, 0) : x + 14, max(y - 12, 0) : y + 14].any()
    ):
        return
    z0 = int(cv.top[x, y]) + 1
    trunk_h = int(rng.integers(*cv.config.trunk_height))
    thick = 2 if rng.random() < 0.65 else 1
    if cv.labels[x : x + thick, y : y + thick, z0 : z0 + trunk_h].any():
        return
    cv.box(x, x + thick, y, y + thick, z0, z0 + trunk_h + 3, TRUNK)
    r = rng.uniform(6, 12)
    rz = rng.uniform(*cv.config.crown_half_height)
    cv.ellipsoid(
        x + thick / 2, y + thick / 2, z0 + trunk_h + rz * 0.6, r, r * rng.uniform(0.8, 1.2), rz, VEGETATION, keep=0.88
    )


def _pole(cv: _Canvas, x: int, y: int, sign: bool) -> None:
    rng = cv.rng
    nx, ny, nz = GRID_SHAPE
    if (
        not (0 <= x < nx and 0 <= y < ny)
        or cv.top[x, y] < 0
        or cv.ego_zone[max(x - 3, 0) : x + 4, max(y - 3, 0) : y + 4].any()
    ):
        return
    z0 = int(cv.top[x, y]) + 1
    h = int(rng.integers(14, 28))
    if cv.labels[x, y, z0 : z0 + h].any():
        return
    cv.box(x, x + 1, y, y + 1, z0, z0 + h, POLE)
    if sign:
        zs = min(z0 + h - 1, nz - 4)
        w = int(rng.integers(4, 7))
        if rng.random() < 0.5:
            cv.box(x - 1, x, y - w // 2, y - w // 2 + w, zs - 2, zs + 2, TRAFFIC_SIGN)
        else:
            cv.box(x - w // 2, x - w // 2 + w, y - 1, y, zs - 2, zs + 2, TRAFFIC_SIGN)
