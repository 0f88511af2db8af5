"""Cameras and images of the synthetic world: calibrations, and JPEGs rendered through them.

Eight cameras mounted around the roof like the Waymo vehicle's, at the real WOD-E2E image sizes
times a scale, with plausible focal lengths, mild lens distortion and a little per-vehicle jitter.
Images are rendered through exactly those calibrations with `pipeline.camera`:

- Ground: the world's ground (grass, asphalt, sidewalks, lane markings, crosswalks, stop lines) is
  drawn once per sequence into a top-down texture (`TEXEL_M` per texel, coarser at small image
  scales). Each camera pixel's ray (`pixel_rays`, which undistorts) is intersected with the ground
  plane once per vehicle, in the vehicle frame; a frame then only moves those hit points by the ego
  pose and samples the texture with `cv2.remap`. Rays above the horizon see sky; distance fades the
  ground into haze.
- Boxes (vehicles, people, cones, barriers, debris, buildings, trees, signs): their faces are
  clipped to the camera's view, projected with `project_to_image`, and painted far to near.
- Light: day, dusk or night tints the sky, scales sun and ambient light, and at night leaves mostly
  what the ego's headlights reach, plus lamps (tail, brake, head and flashing lights). Sensor noise,
  stronger in the dark, gives the JPEGs a realistic size.
"""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np

from pipeline.synth.world import (
    LIGHT_BRAKE,
    LIGHT_FLASH,
    LIGHT_HEAD,
    PATH_DS_M,
    SIDEWALK_M,
    BoxSet,
    Road,
    World,
    rotation,
)
from wod_e2e import camera
from wod_e2e.frames import Calibration
from wod_e2e.schema import CAMERA_SIZES, CameraName

TEXEL_M = 0.1  # ground texture resolution at image scales from FULL_TEXEL_SCALE up
FULL_TEXEL_SCALE = 0.25  # below this image scale the texture coarsens with the pixels
MAX_TEXEL_M = 0.4
VIEW_RANGE_M = 110.0  # texture margin around the ego's positions, and how far boxes are drawn
SHOULDER_M = 1.0
DASH_M, DASH_PERIOD_M = 3.0, 12.0  # lane divider dashes (10 ft every 40 ft)
MAX_HIT_M = 3000.0  # ground hits are clamped here (beyond the texture: background colour)
GRAIN_TILE = 256  # texels of the repeating grain pattern
NEAR_M = 0.2  # boxes are clipped this far in front of a lens
NOISE_MARGIN_PX = 32  # the noise bank is this much larger than an image, for random offsets

# Camera mounts: yaw (deg, left of forward), position (m, vehicle frame), focal length at scale 1 (px).
# The front three overlap by a few degrees; all eight see around the car.
_MOUNTS = {
    CameraName.FRONT: (0.0, (1.75, 0.0, 2.05), 1050.0),
    CameraName.FRONT_LEFT: (47.5, (1.55, 0.45, 2.05), 1050.0),
    CameraName.FRONT_RIGHT: (-47.5, (1.55, -0.45, 2.05), 1050.0),
    CameraName.SIDE_LEFT: (90.0, (1.15, 0.85, 2.0), 1000.0),
    CameraName.SIDE_RIGHT: (-90.0, (1.15, -0.85, 2.0), 1000.0),
    CameraName.REAR_LEFT: (140.0, (0.25, 0.8, 1.95), 1000.0),
    CameraName.REAR: (180.0, (-0.75, 0.0, 1.9), 900.0),
    CameraName.REAR_RIGHT: (-140.0, (0.25, -0.8, 1.95), 1000.0),
}
_PITCH_DEG = 2.0  # every camera looks slightly down

# Ground albedo, BGR 0..255.
_MARKING_WHITE = (225, 225, 225)
_MARKING_YELLOW = (40, 180, 225)
_SIDEWALK = (165, 168, 170)
_CURB = (200, 200, 200)
_BIKE_GREEN = (70, 150, 60)


def _rotation(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(yaw) @ Ry(pitch) @ Rx(roll); positive pitch tilts the camera's x axis down."""
    cy, sy, cp, sp, cr, sr = (math.cos(yaw), math.sin(yaw), math.cos(pitch), math.sin(pitch),
                              math.cos(roll), math.sin(roll))
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return rz @ ry @ rx


@dataclasses.dataclass
class Vehicle:
    """One car of the fleet: its eight calibrations, and the precomputed pixel rays of the cameras
    that are rendered."""

    calibrations: dict[int, Calibration]
    cameras: dict[int, "CameraGeometry"]  # the rendered cameras only
    scale: float  # image size relative to the real cameras


def make_vehicle(rng: np.random.Generator, scale: float, rendered: tuple[int, ...] = tuple(_MOUNTS)) -> Vehicle:
    """A vehicle whose cameras `rendered` are cast (all eight calibrations are drawn either way, so a
    camera's calibration does not depend on which others are rendered)."""
    calibrations = make_calibrations(rng, scale)
    return Vehicle(calibrations, {name: CameraGeometry(c) for name, c in calibrations.items() if name in rendered},
                   scale)


def make_calibrations(rng: np.random.Generator, scale: float) -> dict[int, Calibration]:
    """The eight cameras of one vehicle: real sizes times `scale`, mounts jittered per vehicle."""
    calibrations = {}
    for name, (yaw, position, focal) in _MOUNTS.items():
        width, height = (max(1, round(side * scale)) for side in CAMERA_SIZES[name])
        f = focal * scale * rng.uniform(0.985, 1.015)
        intrinsics = np.array([
            f, f * rng.uniform(0.998, 1.002),
            width / 2 + rng.normal(0, 0.004 * width), height / 2 + rng.normal(0, 0.004 * height),
            rng.normal(-0.05, 0.01), rng.normal(0.01, 0.004), rng.normal(0, 2e-4), rng.normal(0, 2e-4),
            rng.normal(0, 1e-3)])
        extrinsic = np.eye(4)
        extrinsic[:3, :3] = _rotation(math.radians(yaw + rng.normal(0, 0.7)),
                                      math.radians(_PITCH_DEG + rng.normal(0, 0.4)),
                                      math.radians(rng.normal(0, 0.3)))
        extrinsic[:3, 3] = np.asarray(position) + rng.normal(0, 0.02, 3)
        calibrations[int(name)] = Calibration(intrinsics, extrinsic, width, height)
    return calibrations


@dataclasses.dataclass(frozen=True)
class Lighting:
    """The light of one sequence. Colours are BGR 0..255, gains multiply albedo."""

    name: str
    zenith: np.ndarray  # sky colour straight up
    horizon: np.ndarray  # sky colour at the horizon, and the haze that distance fades into
    light: np.ndarray  # (3,) direct light gain
    ambient: float  # share of light that reaches surfaces facing away from the sun
    sun: np.ndarray  # (3,) unit vector towards the sun, world frame
    fog_m: float  # distance at which haze has taken 63 % of the colour
    headlights: float  # gain of the ego's headlights 10 m ahead
    noise: float  # sensor noise standard deviation, DN


def random_lighting(rng: np.random.Generator) -> Lighting:
    """Day (82 %), dusk (12 %) or night (6 %): enough of each to matter, few enough that the light
    does not dominate what a low-resolution view of the scene varies with."""
    kind = rng.choice(["day", "dusk", "night"], p=[0.82, 0.12, 0.06])
    azimuth = rng.uniform(0, 2 * math.pi)
    elevation = math.radians(rng.uniform(25, 65) if kind == "day" else rng.uniform(3, 12))
    sun = np.array([math.cos(azimuth) * math.cos(elevation), math.sin(azimuth) * math.cos(elevation),
                    math.sin(elevation)])
    jitter = rng.uniform(0.95, 1.05) * rng.uniform(0.98, 1.02, 3)
    if kind == "day":
        return Lighting("day", np.array([205, 150, 95]) * jitter, np.array([235, 220, 205]) * jitter,
                        np.full(3, rng.uniform(0.95, 1.2)), 0.55, sun, rng.uniform(400, 900), 0.0, 4.0)
    if kind == "dusk":
        return Lighting("dusk", np.array([150, 110, 95]) * jitter, np.array([150, 175, 215]) * jitter,
                        np.array([0.55, 0.65, 0.8]) * rng.uniform(0.85, 1.05), 0.5, sun,
                        rng.uniform(300, 600), 0.35, 5.0)
    return Lighting("night", np.array([28, 16, 10]) * jitter, np.array([45, 40, 38]) * jitter,
                    np.full(3, rng.uniform(0.08, 0.16)), 1.0, sun, rng.uniform(200, 400), 1.0, 6.5)


EGO_HEADLIGHT_X_M = 3.7  # the ego's headlights, ahead of the rear axle


def headlight_gain(points: np.ndarray, strength: float) -> np.ndarray:
    """(N,) light of the ego's headlights on vehicle-frame points (N, >=2): a forward beam that
    fades with distance and bearing, `strength` at 10 m straight ahead."""
    dx = points[:, 0] - EGO_HEADLIGHT_X_M
    distance = np.hypot(dx, points[:, 1])
    bearing = np.arctan2(points[:, 1], np.maximum(dx, 1e-3))
    beam = np.exp(-(bearing / 0.45) ** 2) * (1 + (10.0 / 28.0) ** 2) / (1 + (distance / 28.0) ** 2)
    return np.where(dx > 0, strength * beam, 0.0)


# --- The ground texture ---------------------------------------------------------------------------

class GroundTexture:
    """The world's ground drawn top-down over the area the cameras can see: `image` (H, W, 3) BGR
    albedo; texel (col, row) covers world (x0 + col * texel_m, y0 + row * texel_m)."""

    SHIFT = 3  # fixed-point bits for sub-texel drawing precision

    def __init__(self, world: World, ego_xy: np.ndarray, rng: np.random.Generator, texel_m: float):
        low, high = ego_xy.min(axis=0) - VIEW_RANGE_M, ego_xy.max(axis=0) + VIEW_RANGE_M
        self.x0, self.y0, self.texel_m = float(low[0]), float(low[1]), texel_m
        width, height = (int(math.ceil(v / texel_m)) for v in high - low)
        rural = not any(road.urban for road in world.roads)
        self.background = np.array([55, 120, 80]) * rng.uniform(0.92, 1.05, 3) if rural or rng.random() < 0.6 \
            else np.array([70, 105, 110]) * rng.uniform(0.92, 1.05, 3)
        # Low-frequency patches over the grass, then the roads on top.
        patches = self.background * rng.normal(1.0, 0.12, (height // 64 + 2, width // 64 + 2, 1))
        self.image = cv2.resize(np.clip(patches, 0, 255).astype(np.uint8), (width, height),
                                interpolation=cv2.INTER_LINEAR)
        asphalt = np.full(3, rng.uniform(75, 95)) * rng.uniform(0.97, 1.03, 3)
        for road in world.roads:
            self._band(road, -(road.right_edge + (SIDEWALK_M if road.urban else SHOULDER_M)),
                       road.left_edge + (SIDEWALK_M if road.urban else SHOULDER_M),
                       _SIDEWALK if road.urban else tuple(0.8 * self.background + 30))
        for road in world.roads:
            if road.urban:
                self._band(road, -(road.right_edge + 0.25), road.left_edge + 0.25, _CURB)
            self._band(road, -road.right_edge, road.left_edge, tuple(asphalt))
        for road in world.roads:
            self._markings(road)
        for crosswalk in world.crosswalks:
            self._crosswalk(world.roads[crosswalk.road], crosswalk.s, crosswalk.depth, crosswalk.bike)
        for stop in world.stop_lines:
            road = world.roads[stop.road]
            self._band(road, -road.right_edge, 0.0, _MARKING_WHITE, stop.s - 0.25, stop.s + 0.25)
        # Fine grain, tiled: asphalt and grass are not flat colours.
        grain = rng.normal(0, 7, (GRAIN_TILE, GRAIN_TILE, 3)).astype(np.int16)
        # Its positive and negative parts, saturated apart: the saturated sum, with uint8 arithmetic.
        tiles = (-(-height // GRAIN_TILE), -(-width // GRAIN_TILE), 1)
        for part, apply in ((np.maximum(grain, 0), cv2.add), (np.maximum(-grain, 0), cv2.subtract)):
            apply(self.image, np.tile(part.astype(np.uint8), tiles)[:height, :width], dst=self.image)

    def texel(self, xy: np.ndarray) -> np.ndarray:
        """Fixed-point texel coordinates (N, 2) int32 of world points, for cv2 drawing."""
        scale = (1 << self.SHIFT) / self.texel_m
        return np.round((np.asarray(xy) - (self.x0, self.y0)) * scale).astype(np.int32)

    def _band(self, road: Road, right: float, left: float, colour, s_from: float = 0.0,
              s_to: float = math.inf) -> None:
        """Fill the strip between lateral offsets right < left along the road (optionally a part)."""
        line = road.line
        i0, i1 = line.index(s_from), line.index(min(s_to, line.length)) + 1
        polygon = np.concatenate([line.offset(left)[i0:i1], line.offset(right)[i0:i1][::-1]])
        cv2.fillPoly(self.image, [self.texel(polygon)], tuple(float(c) for c in colour),
                     cv2.LINE_AA, self.SHIFT)

    def _line(self, road: Road, lateral: float, width: float, colour, dashed: bool) -> None:
        line = road.line
        s = np.arange(len(line.points)) * PATH_DS_M
        keep = np.ones(len(s), dtype=bool)
        for gap in road.marking_gaps:
            keep &= (s < gap[0]) | (s > gap[1])
        if dashed:
            keep &= (s % DASH_PERIOD_M) < DASH_M
        points = self.texel(line.offset(lateral))
        breaks = np.flatnonzero(np.diff(keep.astype(np.int8))) + 1
        runs = [run for run in np.split(np.arange(len(s)), breaks) if keep[run[0]] and len(run) > 1]
        thickness = max(1, round(width / self.texel_m))
        cv2.polylines(self.image, [points[run] for run in runs], False, colour, thickness, cv2.LINE_AA,
                      self.SHIFT)

    def _markings(self, road: Road) -> None:
        w = road.lane_width
        if road.lanes_backward:
            for side in (-0.1, 0.1):
                self._line(road, side, 0.12, _MARKING_YELLOW, dashed=False)
        for k in range(1, road.lanes_forward):
            self._line(road, -k * w, 0.12, _MARKING_WHITE, dashed=True)
        for k in range(1, road.lanes_backward):
            self._line(road, k * w, 0.12, _MARKING_WHITE, dashed=True)
        self._line(road, -road.right_edge + 0.25, 0.15, _MARKING_WHITE, dashed=False)
        if road.lanes_backward:
            self._line(road, road.left_edge - 0.25, 0.15, _MARKING_WHITE, dashed=False)

    def _crosswalk(self, road: Road, s: float, depth: float, bike: bool) -> None:
        if bike:
            self._band(road, -road.right_edge, road.left_edge, _BIKE_GREEN, s - depth / 2, s + depth / 2)
            return
        for d in np.arange(-road.right_edge + 0.3, road.left_edge - 0.3, 1.2):
            self._band(road, d, d + 0.6, _MARKING_WHITE, s - depth / 2, s + depth / 2)


# --- Cameras ----------------------------------------------------------------------------------------

# Box faces as corner indices (corners: bit 0 = +x, bit 1 = +y, bit 2 = top), counter-clockwise
# seen from outside, and their outward normals in the box frame. No bottom face.
_FACES = np.array([[1, 3, 7, 5], [2, 0, 4, 6], [3, 2, 6, 7], [0, 1, 5, 4], [4, 5, 7, 6]])
_FACE_NORMALS = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=np.float64)
_CORNER_SIGNS = np.array([[(i & 1) * 2 - 1, ((i >> 1) & 1) * 2 - 1, (i >> 2) & 1] for i in range(8)],
                         dtype=np.float64)


class CameraGeometry:
    """One camera's pixel rays, cast once per vehicle: where each ray meets the ground in the
    vehicle frame (`hits` (H, W, 2)), how far that is, which rays look at the sky, and the view
    frustum used to clip boxes."""

    def __init__(self, calibration: Calibration):
        self.calibration = calibration
        w, h = calibration.width, calibration.height
        cols, rows = np.meshgrid(np.arange(w, dtype=np.float64) + 0.5, np.arange(h, dtype=np.float64) + 0.5)
        self.origin, rays = camera.pixel_rays(calibration, np.stack([cols.ravel(), rows.ravel()], axis=1))
        rays = rays.astype(np.float32)
        self.down = rays[:, 2] < -1e-4  # (H*W,) rays that meet the ground
        self.distance = np.full(len(rays), MAX_HIT_M, dtype=np.float32)
        self.distance[self.down] = np.minimum(-self.origin[2] / rays[self.down, 2], MAX_HIT_M)
        self.hits = (self.origin[:2] + self.distance[:, None] * rays[:, :2]).astype(np.float32).reshape(h, w, 2)
        self.sky_elevation = np.maximum(rays[~self.down, 2:3], 0.0)  # sine of the elevation of sky rays

        # View frustum for clipping, in OpenCV camera coordinates: |x| <= ax z, |y| <= ay z.
        border = np.array([[0, 0], [w, 0], [0, h], [w, h], [w / 2, 0], [w / 2, h], [0, h / 2], [w, h / 2]])
        K, distortion = camera.camera_matrix(calibration)
        normalized = cv2.undistortPoints(border.reshape(-1, 1, 2).astype(np.float64), K, distortion).reshape(-1, 2)
        self.ax, self.ay = 1.15 * np.abs(normalized).max(axis=0)
        self.R, self.t = camera.vehicle_to_opencv_camera(calibration)

    def light(self, lighting: Lighting) -> tuple[np.ndarray, np.ndarray]:
        """(gain, bias), both (H, W, 3) float32: a ground pixel shows albedo * gain + bias (sun,
        ambient and headlights, then haze); a sky pixel has gain 0 and shows the sky in bias."""
        h, w = self.calibration.height, self.calibration.width
        down = self.down
        haze = np.exp(-self.distance[down] / np.float32(lighting.fog_m))[:, None]
        sun_on_ground = lighting.ambient + (1 - lighting.ambient) * max(lighting.sun[2], 0.0)
        light = (lighting.light * sun_on_ground).astype(np.float32)[None]
        if lighting.headlights:
            hits = self.hits.reshape(-1, 2)[down]
            light = light + headlight_gain(hits, lighting.headlights).astype(np.float32)[:, None]
        gain = np.zeros((len(down), 3), dtype=np.float32)
        gain[down] = light * haze
        bias = np.empty((len(down), 3), dtype=np.float32)
        bias[down] = lighting.horizon.astype(np.float32) * (1 - haze)
        bias[~down] = lighting.horizon + (lighting.zenith - lighting.horizon) * self.sky_elevation ** np.float32(0.6)
        return gain.reshape(h, w, 3), bias.reshape(h, w, 3)

    def clip(self, polygon: np.ndarray) -> np.ndarray:
        """Sutherland-Hodgman: the part of a convex polygon (n, 3), OpenCV camera frame, in view,
        clipped only against the frustum planes that some vertex is outside of."""
        planes = np.array([(0.0, 0.0, 1.0, -NEAR_M), (-1.0, 0.0, self.ax, 0.0), (1.0, 0.0, self.ax, 0.0),
                           (0.0, -1.0, self.ay, 0.0), (0.0, 1.0, self.ay, 0.0)])
        crossed = ((polygon @ planes[:, :3].T + planes[:, 3]) < 0).any(axis=0)
        for a, b, c, d in planes[crossed]:
            if len(polygon) == 0:
                break
            side = polygon @ np.array([a, b, c]) + d
            out = []
            for k in range(len(polygon)):
                p, q, sp, sq = polygon[k], polygon[(k + 1) % len(polygon)], side[k], side[(k + 1) % len(polygon)]
                if sp >= 0:
                    out.append(p)
                if (sp >= 0) != (sq >= 0):
                    out.append(p + (q - p) * (sp / (sp - sq)))
            polygon = np.array(out).reshape(-1, 3)
        return polygon


@dataclasses.dataclass
class _Faces:
    """Box faces in the vehicle frame: corners (F, 4, 3), normals (F, 3), colour (F, 3) BGR 0..255,
    and whether each one is a lamp (not shaded, not hazed)."""

    corners: np.ndarray
    normals: np.ndarray
    albedo: np.ndarray
    light: np.ndarray
    braking: np.ndarray


def _box_faces(boxes: BoxSet, braking: np.ndarray, pose: tuple[float, float, float]) -> _Faces:
    """The faces of boxes within view range, moved into the vehicle frame of `pose` (x, y, yaw)."""
    x, y, yaw = pose
    center = (boxes.center - (x, y)) @ rotation(yaw)
    near = np.hypot(center[:, 0], center[:, 1]) < VIEW_RANGE_M
    center, box_yaw = center[near], boxes.yaw[near] - yaw
    size, z = boxes.size[near], boxes.z[near]
    cb, sb = np.cos(box_yaw), np.sin(box_yaw)
    box_rotation = np.zeros((len(center), 3, 3))
    box_rotation[:, 0, 0], box_rotation[:, 0, 1], box_rotation[:, 1, 0], box_rotation[:, 1, 1] = cb, -sb, sb, cb
    box_rotation[:, 2, 2] = 1.0
    local = _CORNER_SIGNS[None] * np.stack([size[:, 0] / 2, size[:, 1] / 2, size[:, 2]], axis=1)[:, None]
    corners = np.einsum("nij,nkj->nki", box_rotation, local)
    corners += np.concatenate([center, z[:, None]], axis=1)[:, None]
    normals = np.einsum("nij,fj->nfi", box_rotation, _FACE_NORMALS)
    n_faces = len(_FACES)
    return _Faces(corners[:, _FACES].reshape(-1, 4, 3), normals.reshape(-1, 3),
                  np.repeat(boxes.albedo[near] * 255.0, n_faces, axis=0),
                  np.repeat(boxes.light[near], n_faces), np.repeat(braking[near], n_faces))


class Renderer:
    """Renders the frames of one sequence: eight JPEGs per call."""

    def __init__(self, world: World, vehicle: Vehicle, lighting: Lighting, frame_xy: np.ndarray,
                 rng: np.random.Generator, noise_bank: np.ndarray, jpeg_quality: int):
        self.world, self.vehicle, self.lighting = world, vehicle, lighting
        texel_m = min(TEXEL_M * max(1.0, FULL_TEXEL_SCALE / vehicle.scale), MAX_TEXEL_M)
        self.ground = GroundTexture(world, frame_xy, rng, texel_m)
        self.light = {name: geometry.light(lighting) for name, geometry in vehicle.cameras.items()}
        self.noise_bank, self.rng = noise_bank, rng
        self.noise_gain = lighting.noise / 8.0  # the bank holds noise of standard deviation 8
        self.jpeg = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]

    def render(self, step: int, pose: tuple[float, float, float]) -> dict[int, np.ndarray]:
        """BGR images (H, W, 3) uint8 of every rendered camera with the ego at `pose` at simulation `step`."""
        boxes, braking = self.world.boxes_at(step)
        faces = _box_faces(boxes, braking, pose)
        colours = self._face_colours(faces, pose, self.world.clock[step])
        x, y, yaw = pose
        texel = 1.0 / self.ground.texel_m
        origin = np.array([[(x - self.ground.x0) * texel], [(y - self.ground.y0) * texel]])
        to_texture = np.hstack([rotation(yaw) * texel, origin]).astype(np.float32)
        images = {}
        # Each camera's noise offset is drawn whether it is rendered or not, so that a camera's image
        # does not depend on which others are rendered.
        noise_offsets = {name: self.rng.integers(0, NOISE_MARGIN_PX, 2) for name in self.vehicle.calibrations}
        for name, view in self.vehicle.cameras.items():
            maps = cv2.transform(view.hits, to_texture)
            ground = cv2.remap(self.ground.image, maps, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=tuple(float(v) for v in self.ground.background))
            gain, bias = self.light[name]
            image = cv2.convertScaleAbs(ground.astype(np.float32) * gain + bias)
            self._paint(image, view, faces, colours)
            images[name] = self._noisy(image, *noise_offsets[name])
        return images

    def encode(self, images: dict[int, np.ndarray]) -> dict[int, bytes]:
        out = {}
        for name, image in images.items():
            _, jpeg = cv2.imencode(".jpg", image, self.jpeg)
            out[name] = jpeg.tobytes()
        return out

    def _face_colours(self, faces: _Faces, pose, t: float) -> np.ndarray:
        """(F, 3) BGR of each face: albedo lit by sun, ambient and headlights, or a lamp's glow."""
        lighting = self.lighting
        sun = np.array([*(lighting.sun[:2] @ rotation(pose[2])), lighting.sun[2]])
        center = faces.corners.mean(axis=1)
        facing_sun = np.maximum(faces.normals @ sun, 0.0)
        gain = lighting.light[None] * (lighting.ambient + (1 - lighting.ambient) * facing_sun)[:, None]
        to_ego = -center / np.maximum(np.linalg.norm(center, axis=1, keepdims=True), 1e-6)
        facing_ego = np.maximum((faces.normals * to_ego).sum(axis=1), 0.0)
        gain = gain + (headlight_gain(center, lighting.headlights) * (0.3 + 0.7 * facing_ego))[:, None]
        haze = np.exp(-np.linalg.norm(center, axis=1) / lighting.fog_m)[:, None]
        colour = faces.albedo * gain * haze + lighting.horizon[None] * (1 - haze)
        dark = lighting.name != "day"
        brake_on = (faces.light == LIGHT_BRAKE) & (faces.braking | dark)
        brake_level = np.where(faces.braking, 1.0, 0.45)[:, None]
        colour = np.where(brake_on[:, None], np.array([40.0, 40.0, 255.0]) * brake_level, colour)
        head_on = (faces.light == LIGHT_HEAD) & dark
        colour = np.where(head_on[:, None], np.array([235.0, 250.0, 255.0]), colour)
        flash_on = (faces.light == LIGHT_FLASH) & ((np.floor(t * 3.0).astype(int) + np.arange(len(colour))) % 2 == 0)
        colour = np.where(flash_on[:, None], np.minimum(faces.albedo * 1.3 + 60.0, 255.0), colour)
        return colour

    def _paint(self, image: np.ndarray, view: CameraGeometry, faces: _Faces, colours: np.ndarray) -> None:
        """Paint the faces that this camera sees, far to near."""
        if not len(faces.normals):
            return
        center = faces.corners.mean(axis=1)
        facing = ((view.origin - center) * faces.normals).sum(axis=1) > 0
        cam = faces.corners @ view.R.T + view.t  # (F, 4, 3) OpenCV camera frame
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        outside = ((z < NEAR_M).all(1) | (x > view.ax * z).all(1) | (-x > view.ax * z).all(1)
                   | (y > view.ay * z).all(1) | (-y > view.ay * z).all(1))
        candidates = np.flatnonzero(facing & ~outside)
        if not len(candidates):
            return
        inside = ((z >= NEAR_M) & (np.abs(x) <= view.ax * z) & (np.abs(y) <= view.ay * z)).all(1)
        polygons = [cam[f] if inside[f] else view.clip(cam[f]) for f in candidates]
        kept = [(f, p) for f, p in zip(candidates, polygons) if len(p) >= 3]
        if not kept:
            return
        # Back to the vehicle frame, so that every point goes through the one camera model.
        points = np.concatenate([p for _, p in kept])
        pixels, _ = camera.project_to_image((points - view.t) @ view.R, view.calibration)
        order = np.argsort([-np.linalg.norm(center[f] - view.origin) for f, _ in kept])
        bounds = np.cumsum([0] + [len(p) for _, p in kept])
        scale = float(1 << GroundTexture.SHIFT)
        for k in order:
            f = kept[k][0]
            polygon = np.round(pixels[bounds[k]:bounds[k + 1]] * scale).astype(np.int32)
            cv2.fillConvexPoly(image, polygon, tuple(float(v) for v in colours[f]), cv2.LINE_AA,
                               GroundTexture.SHIFT)

    def _noisy(self, image: np.ndarray, dy: int, dx: int) -> np.ndarray:
        h, w = image.shape[:2]
        noise = self.noise_bank[dy:dy + h, dx:dx + w]
        return cv2.scaleAdd(noise, self.noise_gain, image.astype(np.float32)).clip(0, 255).astype(np.uint8)


def noise_bank(rng: np.random.Generator, calibrations_scale: float) -> np.ndarray:
    """(H + margin, W + margin, 3) float32 Gaussian noise of standard deviation 8, large enough for
    every camera at this scale; images take a randomly offset window of it."""
    width = max(round(w * calibrations_scale) for w, _ in CAMERA_SIZES.values()) + NOISE_MARGIN_PX
    height = max(round(h * calibrations_scale) for _, h in CAMERA_SIZES.values()) + NOISE_MARGIN_PX
    return rng.normal(0.0, 8.0, (height, width, 3)).astype(np.float32)
