"""The synthetic world behind one sequence: roads, static boxes, scripted agents, the ego's route.

A world is a flat plane (z = 0) holding roads (centerline polylines with lanes, markings, curbs),
at most one crossing road, static boxes (cones, barriers, debris, buildings, trees, signs) and moving
agents (vehicles, pedestrians, cyclists) whose poses are scripted on the simulation clock. It also
holds what the ego must do: follow a route (which decides the intent), stop at points until a
release time, shift sideways along its route (`pipeline.synth.scenarios` builds worlds,
`pipeline.synth.driver` drives the ego through them).

Everything is in world coordinates: metres, x/y on the ground, yaw counter-clockwise from +x.
Times are seconds on the sequence clock: frame index i is at t = i / FRAME_HZ, and the simulation
starts `LEAD_IN_S` before frame 0 so that every frame has a full past.
"""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from wod_e2e.schema import PAST_STEPS, STATE_HZ, Intent

# --- Clock and ego vehicle ----------------------------------------------------------------------
SIM_DT_S = 0.05  # simulation step: frame times (0.1 s) and state times (0.25 s) fall on it
LEAD_IN_S = PAST_STEPS / STATE_HZ + 0.25  # simulated before frame 0: its whole past, plus one step
TAIL_S = 6.0  # simulated after the last frame: the rater horizon (5.25 s) and a margin
PATH_DS_M = 0.5  # spacing of every road and route polyline
EGO_FRONT_M = 3.9  # rear axle to front bumper: where stop distances and gaps are measured from
EGO_HALF_WIDTH_M = 1.0
SIDEWALK_M = 2.5  # urban roads: curb and sidewalk beyond the outer lanes
_COARSE = 10  # Polyline.project looks at every 10th vertex (5 m) first


# --- Box colours (albedo, BGR in 0..1) and light kinds ------------------------------------------
LIGHT_NONE, LIGHT_BRAKE, LIGHT_HEAD, LIGHT_FLASH = 0, 1, 2, 3

def rotation(yaw: float) -> np.ndarray:
    """(2, 2) the turn by `yaw` counter-clockwise. Points are rows: `local @ R.T` places points of a
    frame with heading `yaw` in the world, and `world @ R` turns world vectors into that frame."""
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s], [s, c]])


@dataclasses.dataclass(frozen=True)
class Polyline:
    """A path sampled every `PATH_DS_M`: points (N, 2); arc length s = index * PATH_DS_M."""

    points: np.ndarray

    @staticmethod
    def resampled(points: np.ndarray) -> "Polyline":
        """Resample any polyline (M, 2) to uniform `PATH_DS_M` spacing."""
        points = np.asarray(points, dtype=np.float64)
        keep = np.concatenate([[True], np.linalg.norm(np.diff(points, axis=0), axis=1) > 1e-9])
        points = points[keep]
        lengths = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
        s = np.arange(0.0, lengths[-1], PATH_DS_M)
        return Polyline(np.stack([np.interp(s, lengths, points[:, 0]),
                                  np.interp(s, lengths, points[:, 1])], axis=1))

    @property
    def length(self) -> float:
        return (len(self.points) - 1) * PATH_DS_M

    @functools.cached_property
    def headings(self) -> np.ndarray:
        """(N,) direction of travel at each point."""
        step = np.gradient(self.points, axis=0)
        return np.arctan2(step[:, 1], step[:, 0])

    @functools.cached_property
    def normals(self) -> np.ndarray:
        """(N, 2) unit vectors to the left of the direction of travel."""
        h = self.headings
        return np.stack([-np.sin(h), np.cos(h)], axis=1)

    @functools.cached_property
    def curvature(self) -> np.ndarray:
        """(N,) signed curvature (1/m, positive turning left), lightly smoothed."""
        dh = np.gradient(np.unwrap(self.headings)) / PATH_DS_M
        kernel = np.ones(5) / 5
        return np.convolve(np.pad(dh, 2, mode="edge"), kernel, mode="valid")

    def index(self, s: float) -> int:
        return int(np.clip(round(s / PATH_DS_M), 0, len(self.points) - 1))

    def offset(self, lateral) -> np.ndarray:
        """(N, 2) points shifted `lateral` metres (scalar or (N,)) to the left."""
        return self.points + np.asarray(lateral, dtype=np.float64).reshape(-1, 1) * self.normals

    def project(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length (M,) of the nearest vertex and signed lateral offset (M,, left positive).

        Coarse to fine: the nearest of every `_COARSE`-th vertex, then the nearest within a
        window around it. Exact for points within a few metres of the line, which is what
        lane and clearance tests ask about.
        """
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        coarse = self.points[::_COARSE]
        nearest = np.empty(len(xy), dtype=np.int64)
        for start in range(0, len(xy), 256):  # bounded memory: (256, N / _COARSE) distances at a time
            chunk = xy[start:start + 256]
            nearest[start:start + 256] = ((chunk[:, None] - coarse[None]) ** 2).sum(axis=2).argmin(axis=1)
        window = np.clip(nearest[:, None] * _COARSE + np.arange(-_COARSE, _COARSE + 1), 0, len(self.points) - 1)
        d2 = ((xy[:, None] - self.points[window]) ** 2).sum(axis=2)
        nearest = window[np.arange(len(xy)), d2.argmin(axis=1)]
        lateral = ((xy - self.points[nearest]) * self.normals[nearest]).sum(axis=1)
        return nearest * PATH_DS_M, lateral


def centerline(start: tuple[float, float], heading: float,
               segments: list[tuple[float, float]]) -> Polyline:
    """A road centerline from (length m, curvature 1/m) segments: straights and circular arcs."""
    curvatures = np.concatenate([np.full(max(1, round(length / PATH_DS_M)), kappa)
                                 for length, kappa in segments])
    headings = heading + np.concatenate([[0.0], np.cumsum(curvatures * PATH_DS_M)])
    mid = (headings[:-1] + headings[1:]) / 2  # midpoint rule: exact chords of a circular arc
    steps = PATH_DS_M * np.stack([np.cos(mid), np.sin(mid)], axis=1)
    return Polyline(np.asarray(start) + np.concatenate([[[0.0, 0.0]], np.cumsum(steps, axis=0)]))


@dataclasses.dataclass(frozen=True)
class Road:
    """A road: traffic in the centerline's direction keeps to its right (negative lateral)."""

    line: Polyline
    lane_width: float
    lanes_forward: int  # lanes right of the centerline, in its direction
    lanes_backward: int  # opposing lanes left of it (0: one-way)
    urban: bool  # curbs and sidewalks (urban) or grass shoulders
    marking_gaps: tuple[tuple[float, float], ...] = ()  # s ranges without lane markings (junctions)

    @property
    def right_edge(self) -> float:
        return self.lanes_forward * self.lane_width

    @property
    def left_edge(self) -> float:
        return self.lanes_backward * self.lane_width

    def lane_center(self, lane: int) -> float:
        """Lateral offset of forward lane `lane` (0 is the one next to the centerline)."""
        return -(lane + 0.5) * self.lane_width

    def at(self, s: float, lateral: float) -> np.ndarray:
        """(2,) the point `lateral` metres left of the centerline at arc length s."""
        i = self.line.index(s)
        return self.line.points[i] + lateral * self.line.normals[i]

    def lane_change_shift(self, lane: int) -> float:
        """Lateral shift from forward lane `lane` into its neighbour (two forward lanes)."""
        return self.lane_center(1 - lane) - self.lane_center(lane)


@dataclasses.dataclass(frozen=True)
class Crosswalk:
    """Zebra stripes across a road at arc length s (of `road`), `depth` metres along it."""

    road: int
    s: float
    depth: float = 3.0
    bike: bool = False  # a green-painted bike crossing instead of zebra stripes


@dataclasses.dataclass(frozen=True)
class StopLine:
    """A white line across the forward lanes of `road` at arc length s."""

    road: int
    s: float


@dataclasses.dataclass
class BoxSet:
    """Boxes standing on the ground plane: centre (N, 2), yaw (N,), size (N, 3) length x width x
    height, bottom height z (N,), albedo (N, 3) BGR in 0..1, light kind (N,)."""

    center: np.ndarray
    yaw: np.ndarray
    size: np.ndarray
    z: np.ndarray
    albedo: np.ndarray
    light: np.ndarray

    @staticmethod
    def of(rows: list[tuple]) -> "BoxSet":
        """From rows (x, y, yaw, length, width, height, z, albedo (3,), light)."""
        if not rows:
            return BoxSet(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 3)), np.zeros(0),
                          np.zeros((0, 3)), np.zeros(0, dtype=np.int64))
        x, y, yaw, length, width, height, z, albedo, light = zip(*rows)
        return BoxSet(np.stack([x, y], axis=1).astype(np.float64), np.asarray(yaw, dtype=np.float64),
                      np.stack([length, width, height], axis=1).astype(np.float64),
                      np.asarray(z, dtype=np.float64), np.asarray(albedo, dtype=np.float64),
                      np.asarray(light, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.yaw)

    def placed(self, xy: np.ndarray, yaw: float) -> "BoxSet":
        """These boxes (in a local frame) moved to pose (xy, yaw) in the world."""
        center = self.center @ rotation(yaw).T + xy
        return dataclasses.replace(self, center=center, yaw=self.yaw + yaw)

    def subset(self, keep: np.ndarray) -> "BoxSet":
        return BoxSet(*(getattr(self, f.name)[keep] for f in dataclasses.fields(BoxSet)))

    @staticmethod
    def concat(sets: list["BoxSet"]) -> "BoxSet":
        sets = [b for b in sets if len(b)] or [BoxSet.of([])]
        return BoxSet(*(np.concatenate([getattr(b, f.name) for b in sets])
                        for f in dataclasses.fields(BoxSet)))


@dataclasses.dataclass
class Agent:
    """A moving (or parked) object: parts (in its own frame, x forward), pose per simulation step."""

    parts: BoxSet
    xy: np.ndarray  # (T, 2)
    yaw: np.ndarray  # (T,)
    braking: np.ndarray  # (T,) bool: brake lights on
    length: float
    width: float
    is_lead_candidate: bool = True  # the ego follows it when it is in the ego's corridor


@dataclasses.dataclass(frozen=True)
class Stop:
    """Stop with the front bumper at route arc length s while active_from <= t < until.

    `wait_s` (stop lines): the stop is released that long after the ego has come to rest at it.
    """

    s: float
    active_from: float = -math.inf
    until: float = math.inf
    wait_s: float | None = None


@dataclasses.dataclass(frozen=True)
class LateralMove:
    """Shift `shift` metres sideways (left positive) between route arc lengths s_start and s_end,
    and stay there; moves add up, so a swerve is a move out and a move back."""

    s_start: float
    s_end: float
    shift: float


@dataclasses.dataclass(frozen=True)
class DriverStyle:
    cruise_speed: float  # m/s
    brake_decel: float  # planned constant deceleration before a stop, m/s^2
    max_accel: float  # m/s^2
    lateral_accel: float  # curve speed limit sqrt(lateral_accel / curvature), m/s^2
    time_headway: float  # IDM desired time gap, s
    lateral_bias: float = 0.0  # m left of the route (rater alternatives)
    ignore_events: bool = False  # no stops, moves or car following (the unsafe rater trajectory)


@dataclasses.dataclass
class World:
    """Everything about one sequence that the driver, the renderer and the raters need."""

    scenario: str
    cluster: str
    clock: np.ndarray  # (T,) simulation times, starting at -LEAD_IN_S
    roads: list[Road]
    crosswalks: list[Crosswalk]
    stop_lines: list[StopLine]
    static: BoxSet
    agents: list[Agent]
    route: Polyline  # the nominal path of the ego's rear axle: its lane centre, turns included
    turn: Intent  # the route's turn (GO_STRAIGHT when it has none)
    turn_end_s: float  # route arc length where the turn is complete (the intent applies before it)
    stops: list[Stop]
    moves: list[LateralMove]
    slow_zones: list[tuple[float, float, float]]  # (s_start, s_end, speed limit) along the route
    style: DriverStyle
    wrong_route: Polyline  # what an unsafe driver follows: straight on at a turn, off a curve...

    def boxes_at(self, step: int) -> tuple[BoxSet, np.ndarray]:
        """Every box in the world at a simulation step, and a (N,) bool 'brake lights on'."""
        sets, braking = [self.static], [np.zeros(len(self.static), dtype=bool)]
        for agent in self.agents:
            sets.append(agent.parts.placed(agent.xy[step], float(agent.yaw[step])))
            braking.append(np.full(len(agent.parts), bool(agent.braking[step])))
        return BoxSet.concat(sets), np.concatenate(braking)


@dataclasses.dataclass
class Track:
    """The ego's simulated states, one row per simulation step, world frame."""

    xy: np.ndarray  # (T, 2) rear-axle position
    yaw: np.ndarray  # (T,)
    velocity: np.ndarray  # (T, 2)
    acceleration: np.ndarray  # (T, 2)
    s: np.ndarray  # (T,) arc length along the path it followed
