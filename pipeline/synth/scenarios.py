"""The scenarios: random worlds built around one scripted event each.

Every sequence is built around one scenario kind (`SCENARIOS`): a curve, an intersection turn, a
lane closed by construction, debris, a pedestrian or cyclist crossing, a lead vehicle braking, a
cut-in, a stopped or special vehicle. The scenario decides the route (and so the intent), the stops
and sideways moves the ego must make, and the agents around it; dressing adds buildings, trees,
poles and oncoming traffic.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Callable

import numpy as np

from pipeline.synth.driver import IDM_MIN_GAP_M, random_style
from pipeline.synth.world import (
    EGO_FRONT_M,
    EGO_HALF_WIDTH_M,
    LEAD_IN_S,
    LIGHT_BRAKE,
    LIGHT_FLASH,
    LIGHT_HEAD,
    LIGHT_NONE,
    PATH_DS_M,
    SIDEWALK_M,
    SIM_DT_S,
    TAIL_S,
    Agent,
    BoxSet,
    Crosswalk,
    DriverStyle,
    LateralMove,
    Polyline,
    Road,
    Stop,
    StopLine,
    World,
    centerline,
)
from wod_e2e.schema import Intent

ROAD_BEHIND_M = 150.0  # road built behind the ego's start, so the rear cameras see road
ROUTE_AHEAD_M = 420.0  # route length from the ego's start: more than it can drive in a sequence
CROSS_ROAD_HALF_LENGTH_M = 220.0

# --- Scenario clusters --------------------------------------------------------------------------
# The 11 cluster names of the WOD-E2E metrics proto. Readers treat them as opaque labels read from
# `val_sequence_name_to_scenario_cluster.json`; this list only names what the generator writes.
# Spotlight never occurs here, as it never occurs in the real val split.
SCENARIO_CLUSTERS = (
    "Construction", "Intersection", "Pedestrian", "Cyclist", "Multi-Lane Maneuvers",
    "Single-Lane Maneuvers", "Cut-ins", "Foreign Object Debris", "Special Vehicles", "Spotlight",
    "Others")

_ORANGE = (0.05, 0.45, 0.95)
_YELLOW = (0.05, 0.8, 0.95)
_WHITE = (0.9, 0.9, 0.9)
_RED_LIGHT = (0.1, 0.1, 0.9)
_CAR_COLOURS = ((0.85, 0.85, 0.85), (0.1, 0.1, 0.1), (0.55, 0.55, 0.55), (0.6, 0.25, 0.1),
                (0.15, 0.15, 0.65), (0.2, 0.45, 0.2), (0.7, 0.7, 0.75), (0.1, 0.35, 0.75))
_CLOTHES = ((0.1, 0.6, 0.95), (0.9, 0.3, 0.2), (0.2, 0.8, 0.3), (0.9, 0.9, 0.95), (0.1, 0.1, 0.8))
_SKIN = (0.45, 0.6, 0.8)



# --- Object shapes (local frames, x forward) -------------------------------------------------------

def _car(rng) -> BoxSet:
    """A car: dark underbody, painted body, dark cabin, brake lights at the back, headlights at the front."""
    length = rng.uniform(4.2, 5.0)
    width = rng.uniform(1.8, 1.95)
    colour = _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))]
    half = length / 2
    return BoxSet.of([
        (0.0, 0.0, 0.0, length - 0.3, width - 0.1, 0.4, 0.0, (0.08, 0.08, 0.08), LIGHT_NONE),
        (0.0, 0.0, 0.0, length, width, 0.55, 0.35, colour, LIGHT_NONE),
        (-0.2, 0.0, 0.0, length * 0.55, width - 0.15, 0.5, 0.9, (0.25, 0.22, 0.2), LIGHT_NONE),
        (-half + 0.05, 0.6, 0.0, 0.1, 0.35, 0.18, 0.7, _RED_LIGHT, LIGHT_BRAKE),
        (-half + 0.05, -0.6, 0.0, 0.1, 0.35, 0.18, 0.7, _RED_LIGHT, LIGHT_BRAKE),
        (half - 0.05, 0.6, 0.0, 0.1, 0.3, 0.15, 0.6, _WHITE, LIGHT_HEAD),
        (half - 0.05, -0.6, 0.0, 0.1, 0.3, 0.15, 0.6, _WHITE, LIGHT_HEAD)])


def _truck(rng, kind: str) -> BoxSet:
    """A large vehicle: 'fire', 'ambulance', 'bus' (school bus) or 'box' (delivery truck)."""
    colour = {"fire": (0.1, 0.1, 0.8), "ambulance": (0.92, 0.92, 0.92), "bus": (0.05, 0.75, 0.95),
              "box": (0.85, 0.85, 0.8)}[kind]
    length = {"fire": 9.0, "ambulance": 6.5, "bus": 11.0, "box": 7.5}[kind]
    height = {"fire": 3.1, "ambulance": 2.8, "bus": 3.2, "box": 3.4}[kind]
    half = length / 2
    rows = [(0.0, 0.0, 0.0, length - 0.4, 2.3, 0.6, 0.0, (0.08, 0.08, 0.08), LIGHT_NONE),
            (0.0, 0.0, 0.0, length, 2.5, height - 0.6, 0.5, colour, LIGHT_NONE),
            (half - 0.5, 0.0, 0.0, 0.9, 2.3, 0.7, height - 1.2, (0.25, 0.22, 0.2), LIGHT_NONE),
            (-half + 0.05, 0.95, 0.0, 0.1, 0.4, 0.25, 0.9, _RED_LIGHT, LIGHT_BRAKE),
            (-half + 0.05, -0.95, 0.0, 0.1, 0.4, 0.25, 0.9, _RED_LIGHT, LIGHT_BRAKE)]
    if kind in ("fire", "ambulance"):
        rows += [(half - 1.0, 0.6, 0.0, 0.5, 0.7, 0.25, height - 0.1, (0.9, 0.2, 0.1), LIGHT_FLASH),
                 (half - 1.0, -0.6, 0.0, 0.5, 0.7, 0.25, height - 0.1, (0.1, 0.1, 0.95), LIGHT_FLASH)]
    return BoxSet.of(rows)


def _pedestrian(rng) -> BoxSet:
    shirt = _CLOTHES[rng.integers(len(_CLOTHES))]
    return BoxSet.of([(0.0, 0.0, 0.0, 0.3, 0.4, 0.85, 0.0, (0.25, 0.2, 0.15), LIGHT_NONE),
                      (0.0, 0.0, 0.0, 0.3, 0.5, 0.65, 0.85, shirt, LIGHT_NONE),
                      (0.0, 0.0, 0.0, 0.22, 0.2, 0.25, 1.5, _SKIN, LIGHT_NONE)])


def _cyclist(rng) -> BoxSet:
    jersey = _CLOTHES[rng.integers(len(_CLOTHES))]
    return BoxSet.of([(0.0, 0.0, 0.0, 1.75, 0.12, 0.9, 0.0, (0.1, 0.1, 0.1), LIGHT_NONE),
                      (-0.1, 0.0, 0.0, 0.55, 0.45, 0.7, 0.9, jersey, LIGHT_NONE),
                      (0.1, 0.0, 0.0, 0.25, 0.22, 0.25, 1.6, _SKIN, LIGHT_NONE),
                      (-0.85, 0.0, 0.0, 0.05, 0.1, 0.1, 0.8, _RED_LIGHT, LIGHT_BRAKE)])


def _tree(rng, x, y) -> list[tuple]:
    crown = rng.uniform(2.5, 5.0)
    green = (rng.uniform(0.1, 0.2), rng.uniform(0.3, 0.5), rng.uniform(0.15, 0.25))
    return [(x, y, 0.0, 0.4, 0.4, 2.5, 0.0, (0.1, 0.2, 0.3), LIGHT_NONE),
            (x, y, rng.uniform(0, 1.5), crown, crown, crown * rng.uniform(0.9, 1.5), 2.0, green, LIGHT_NONE)]


# --- Scenario building blocks -------------------------------------------------------------------

# How much later than the builders' windows an event may come. The later it may come, the more
# frames whose 5 s future holds none of it, as most real frames do: this trades the kinematic
# baselines' error (brought to the real val's, README "The synthetic data against the real") against
# how much the cameras add (the ridge check, bench/vision_probe.py).
EVENT_LATE_S = 2.5


@dataclasses.dataclass
class _Setting:
    """Random choices shared by every scenario builder."""

    rng: np.random.Generator
    clock: np.ndarray
    style: DriverStyle
    frames_span_s: float

    def reached_at(self, t_lo: float, t_hi: float) -> float:
        """Route distance a cruising ego covers from its start until a random time in
        [t_lo, t_hi + EVENT_LATE_S]."""
        return self.style.cruise_speed * (self.rng.uniform(t_lo, t_hi + EVENT_LATE_S) + LEAD_IN_S)

    def event_distance(self) -> float:
        """Where an event happens: reached between frame 0 and a few seconds after the last frame,
        so that the sequence's frames see it from different distances, and some before any reaction."""
        return self.reached_at(0.5, self.frames_span_s + 3.0)


def _road(rng, line: Polyline | None = None, *, lanes_forward=None, urban=None) -> Road:
    """A road along `line` (by default straight ahead from the origin, long enough for any sequence)."""
    line = line or centerline((0.0, 0.0), 0.0, [(ROAD_BEHIND_M + ROUTE_AHEAD_M, 0.0)])
    lanes_forward = lanes_forward or int(rng.choice([1, 2], p=[0.7, 0.3]))
    lanes_backward = int(rng.choice([1, 2], p=[0.75, 0.25])) if lanes_forward == 1 else lanes_forward
    urban = bool(rng.random() < 0.55) if urban is None else urban
    return Road(line, float(rng.uniform(3.1, 3.8)), lanes_forward, lanes_backward, urban)


def _lane_route(road: Road, lane: int) -> Polyline:
    """The centre of forward lane `lane`, from the ego's start (road arc length ROAD_BEHIND_M)."""
    line = road.line
    return Polyline.resampled(line.offset(road.lane_center(lane))[line.index(ROAD_BEHIND_M):])


def _tangent_route(route: Polyline, s: float) -> Polyline:
    """The route up to arc length s, then straight on along its heading there."""
    i = route.index(s)
    heading = route.headings[i]
    ahead = np.arange(1, int(ROUTE_AHEAD_M / PATH_DS_M))[:, None] * PATH_DS_M
    ahead = route.points[i] + ahead * np.array([math.cos(heading), math.sin(heading)])
    return Polyline.resampled(np.concatenate([route.points[:i + 1], ahead]))


def _static_agent(parts: BoxSet, xy, yaw: float, clock: np.ndarray, lead: bool = True) -> Agent:
    """A vehicle standing still, brake lights on."""
    n = len(clock)
    return Agent(parts, np.tile(np.asarray(xy, dtype=np.float64), (n, 1)), np.full(n, yaw),
                 np.ones(n, dtype=bool), float(parts.size[:, 0].max()), float(parts.size[:, 1].max()), lead)


def _agent_on_road(parts: BoxSet, road: Road, s: np.ndarray, lateral: np.ndarray, braking: np.ndarray,
                   reverse: bool = False, lead: bool = True) -> Agent:
    """An agent moved along a road: arc length s (T,) and lateral offset (T,) on the clock; it faces
    where it goes (or along the road, reversed for oncoming traffic, while it stands)."""
    line = road.line
    i = np.clip(np.round(s / PATH_DS_M).astype(int), 0, len(line.points) - 1)
    xy = line.points[i] + lateral[:, None] * line.normals[i]
    step = np.gradient(xy, axis=0)
    moving = np.linalg.norm(step, axis=1) > 1e-4
    yaw = np.where(moving, np.arctan2(step[:, 1], step[:, 0]), line.headings[i] + (math.pi if reverse else 0.0))
    return Agent(parts, xy, yaw, np.asarray(braking, dtype=bool), float(parts.size[:, 0].max()),
                 float(parts.size[:, 1].max()), lead)


def _travelled(speed: np.ndarray, s0: float) -> np.ndarray:
    """(T,) arc length on the clock of something starting at s0 with speeds (T,)."""
    return s0 + np.concatenate([[0.0], np.cumsum(speed[:-1] * SIM_DT_S)])


def _world(setting: _Setting, roads: list[Road], route: Polyline, *, turn=Intent.GO_STRAIGHT,
           turn_end_s=0.0, stops=(), moves=(), slow_zones=(), static=(), agents=(), crosswalks=(),
           stop_lines=(), wrong_route=None) -> World:
    """A World for a builder; `build_world` names its scenario and cluster."""
    return World(
        scenario="", cluster="", clock=setting.clock, roads=roads,
        crosswalks=list(crosswalks), stop_lines=list(stop_lines), static=BoxSet.of(list(static)),
        agents=list(agents), route=route, turn=turn, turn_end_s=turn_end_s, stops=list(stops),
        moves=list(moves), slow_zones=list(slow_zones), style=setting.style,
        wrong_route=route if wrong_route is None else wrong_route)


def _swerve(s_obstacle: float, length: float, shift: float, speed: float):
    """Moves out by `shift` before an obstacle at route arc length s_obstacle and back after it,
    and the slow zone that goes with them."""
    transition = max(15.0, 1.6 * speed)
    moves = [LateralMove(s_obstacle - transition - 4.0, s_obstacle - 4.0, shift),
             LateralMove(s_obstacle + length + 3.0, s_obstacle + length + 3.0 + transition, -shift)]
    return moves, [(s_obstacle - transition - 10.0, s_obstacle + length + transition, min(speed, 7.0))]


def _lane_change(s_obstacle: float, shift: float, speed: float) -> list[LateralMove]:
    """A lane change completed 8 m before an obstacle at route arc length s_obstacle."""
    length = max(25.0, 3.0 * speed)
    return [LateralMove(s_obstacle - length - 8.0, s_obstacle - 8.0, shift)]


def _sign(road: Road, s: float, albedo, height: float = 2.0) -> list[tuple]:
    """A square sign on a pole on the right shoulder, facing oncoming ego traffic."""
    x, y = road.at(s, -(road.right_edge + 1.0))
    return [(x, y, 0.0, 0.1, 0.1, height, 0.0, (0.6, 0.6, 0.6), LIGHT_NONE),
            (x, y, 0.0, 0.08, 0.85, 0.85, height, albedo, LIGHT_NONE)]


def _gantry(road: Road, s: float, albedo, panels: int) -> list[tuple]:
    """A beam across the whole road on a pole at each side, with `panels` panels (signal heads or
    signs) hung over the forward lanes: what announces a junction or a crossing from afar. The
    beam spans the sky between the roadside walls, so even a 16x16 view shows it from some 30 m."""
    right, left = road.at(s, -(road.right_edge + 1.0)), road.at(s, road.left_edge + 1.0)
    middle = road.at(s, (road.left_edge - road.right_edge) / 2)
    heading = float(road.line.headings[road.line.index(s)])
    rows = [(*right, 0.0, 0.3, 0.3, 6.0, 0.0, _YELLOW, LIGHT_NONE),
            (*left, 0.0, 0.3, 0.3, 6.0, 0.0, _YELLOW, LIGHT_NONE),
            (*middle, heading + math.pi / 2, road.right_edge + road.left_edge + 2.3, 0.4, 0.9, 5.1,
             _YELLOW, LIGHT_NONE)]
    for k in range(panels):
        x, y = road.at(s, road.lane_center(k % road.lanes_forward) + 0.4 * (k // road.lanes_forward))
        rows.append((x, y, heading, 0.3, 1.0, 1.2, 3.9, albedo, LIGHT_NONE))
    return rows


# --- Scenarios ------------------------------------------------------------------------------------

def _cruise(setting: _Setting) -> World:
    """A straight road with nothing to react to."""
    road = _road(setting.rng)
    lane = int(setting.rng.integers(road.lanes_forward))
    return _world(setting, [road], _lane_route(road, lane))


def _curve(setting: _Setting) -> World:
    """The road bends (once, or in an S) ahead; the ego drives straight until it gets there and
    slows down for it where it is tight."""
    rng = setting.rng
    start = ROAD_BEHIND_M + setting.reached_at(0.3, setting.frames_span_s + 2.0)
    segments = [(start, 0.0)]
    sign = rng.choice([-1.0, 1.0])
    for _ in range(1 + int(rng.random() < 0.3)):
        radius = rng.uniform(20.0, 70.0)
        segments += [(radius * math.radians(rng.uniform(45.0, 110.0)), sign / radius),
                     (rng.uniform(10.0, 40.0), 0.0)]
        sign = -sign
    segments.append((ROUTE_AHEAD_M, 0.0))
    road = _road(rng, centerline((0.0, 0.0), 0.0, segments))
    route = _lane_route(road, int(rng.integers(road.lanes_forward)))
    # Large chevron boards along the outside of the first bend, every 8 m.
    outside = -(road.right_edge + 1.0) if segments[1][1] > 0 else road.left_edge + 1.0
    static = []
    for s in np.arange(start, start + segments[1][0], 8.0):
        x, y = road.at(s, outside)
        heading = float(road.line.headings[road.line.index(s)])
        static += [(x, y, 0.0, 0.1, 0.1, 1.0, 0.0, (0.5, 0.5, 0.5), LIGHT_NONE),
                   (x, y, heading, 0.08, 1.5, 1.8, 1.0, _YELLOW, LIGHT_NONE)]
    return _world(setting, [road], route, static=static,
                  wrong_route=_tangent_route(route, start - ROAD_BEHIND_M))


def _intersection(setting: _Setting) -> World:
    """A crossing road ahead, with a stop line and a stop sign: stop, then turn left or right (the
    intent says which, the images say where) or go straight."""
    rng = setting.rng
    road = _road(rng)
    # Reached between 1 s after the first frame and 4 s (+ EVENT_LATE_S) after the last: the stop
    # before a junction much farther away would fall inside a frame's future while its gantry is too
    # small to see.
    s_junction = ROAD_BEHIND_M + max(25.0, setting.reached_at(1.0, setting.frames_span_s + 4.0))
    junction = road.line.points[road.line.index(s_junction)]
    lanes = int(rng.choice([1, 2]))
    cross_line = centerline((junction[0], junction[1] - CROSS_ROAD_HALF_LENGTH_M), math.pi / 2,
                            [(2 * CROSS_ROAD_HALF_LENGTH_M, 0.0)])
    cross = Road(cross_line, float(rng.uniform(3.1, 3.8)), lanes, lanes, road.urban)
    half_cross, half_road = cross.right_edge, max(road.left_edge, road.right_edge)
    road = dataclasses.replace(road, marking_gaps=((s_junction - half_cross - 1, s_junction + half_cross + 1),))
    cross = dataclasses.replace(cross, marking_gaps=(
        (CROSS_ROAD_HALF_LENGTH_M - half_road - 1, CROSS_ROAD_HALF_LENGTH_M + half_road + 1),))
    turn = Intent(rng.choice([Intent.GO_LEFT, Intent.GO_RIGHT, Intent.GO_STRAIGHT], p=[0.3, 0.3, 0.4]))
    # Left turns go from the inner lane to the inner lane, right turns from outer to outer.
    lane = road.lanes_forward - 1 if turn == Intent.GO_RIGHT else 0

    def turning(direction: Intent) -> tuple[Polyline, float]:
        """The route turning at the junction, and the arc length where the turn is complete.
        Built in the junction frame: x along the road, y to its left, the cross road along y."""
        sigma = 1.0 if direction == Intent.GO_LEFT else -1.0
        lane_in = road.lane_center(lane)
        if direction == Intent.GO_LEFT:
            lane_out, radius = 0.5 * cross.lane_width, rng.uniform(11.0, 13.0)
        else:
            lane_out, radius = -(cross.lanes_backward - 0.5) * cross.lane_width, rng.uniform(7.0, 8.0)
        center = np.array([lane_out - radius, lane_in + sigma * radius])
        phi = np.linspace(-sigma * math.pi / 2, 0.0, 60)
        arc = center + radius * np.stack([np.cos(phi), np.sin(phi)], axis=1)
        before_x = np.arange(ROAD_BEHIND_M - s_junction, arc[0, 0], PATH_DS_M)
        before = np.stack([before_x, np.full(len(before_x), lane_in)], axis=1)
        after_y = arc[-1, 1] + sigma * np.arange(PATH_DS_M, CROSS_ROAD_HALF_LENGTH_M - 10.0, PATH_DS_M)
        after = np.stack([np.full(len(after_y), lane_out), after_y], axis=1)
        route = Polyline.resampled(np.concatenate([before, arc, after]) + junction)
        return route, len(before_x) * PATH_DS_M + radius * math.pi / 2

    straight = _lane_route(road, lane)
    if turn == Intent.GO_STRAIGHT:
        (route, turn_end), wrong = (straight, 0.0), turning(Intent.GO_RIGHT)[0]
    else:
        (route, turn_end), wrong = turning(turn), straight
    crosswalks = [Crosswalk(0, s_junction - half_cross - 2.5), Crosswalk(0, s_junction + half_cross + 2.5),
                  Crosswalk(1, CROSS_ROAD_HALF_LENGTH_M - half_road - 2.5),
                  Crosswalk(1, CROSS_ROAD_HALF_LENGTH_M + half_road + 2.5)]
    stop_s = s_junction - half_cross - 5.0
    stops = [Stop(stop_s - ROAD_BEHIND_M, wait_s=float(rng.uniform(1.0, 1.3)))]
    stop_lines = [StopLine(0, stop_s), StopLine(1, CROSS_ROAD_HALF_LENGTH_M - half_road - 5.0)]
    static = _gantry(road, s_junction - half_cross - 1.0, _YELLOW, road.lanes_forward)
    static += _sign(road, stop_s, (0.1, 0.1, 0.85))
    agents = []
    if rng.random() < 0.6:  # a car waiting on the cross road, out of the ego's way
        xy = cross.at(CROSS_ROAD_HALF_LENGTH_M - half_road - 9.0, cross.lane_center(0))
        agents.append(_static_agent(_car(rng), xy, math.pi / 2, setting.clock, lead=False))
    return _world(setting, [road, cross], route, turn=turn,
                  turn_end_s=turn_end, stops=stops, static=static, agents=agents,
                  crosswalks=crosswalks, stop_lines=stop_lines, wrong_route=wrong)


def _construction(setting: _Setting) -> World:
    """Cones, barriers and a yellow machine close the ego's lane: change lanes where there is a
    second one, swerve through the opposing lane on a single-lane road, stop where the road is closed."""
    rng = setting.rng
    road = _road(rng)
    lane = int(rng.integers(road.lanes_forward))
    lane_d, lane_w = road.lane_center(lane), road.lane_width
    s_zone = ROAD_BEHIND_M + setting.event_distance()
    zone = rng.uniform(20.0, 45.0)
    closure = "lane" if road.lanes_forward > 1 or rng.random() < 0.7 else "road"
    right, width = ((lane_d - lane_w / 2, lane_w) if closure == "lane"
                    else (-road.right_edge, road.right_edge + road.left_edge))
    static = _sign(road, s_zone - 60.0, _ORANGE, 1.4)
    # An arrow-board trailer in the closed lane: tall enough to stand out against the sky.
    x, y = road.at(s_zone - 16.0, lane_d)
    heading = float(road.line.headings[road.line.index(s_zone - 16.0)])
    static += [(x, y, heading, 2.5, 1.8, 1.0, 0.3, (0.1, 0.1, 0.1), LIGHT_NONE),
               (x + 1.0, y, heading, 0.2, 2.4, 1.6, 1.4, _YELLOW, LIGHT_FLASH)]
    for u in np.linspace(0.0, 1.0, 6):  # a taper of cones across the closed width
        static.append((*road.at(s_zone - 12.0 + 12.0 * u, right + 0.3 + u * (width - 0.6)), 0.0,
                       0.4, 0.4, 0.75, 0.0, _ORANGE, LIGHT_NONE))
    for d in np.arange(right + 1.0, right + width - 0.5, 2.2):  # striped barriers across it
        xy = road.at(s_zone, d)
        static += [(*xy, math.pi / 2, 2.0, 0.6, 0.7, 0.0, _ORANGE, LIGHT_NONE),
                   (*xy, math.pi / 2, 2.0, 0.6, 0.5, 0.7, _WHITE, LIGHT_NONE)]
    for s in np.arange(s_zone + 4.0, s_zone + zone, 6.0):
        static.append((*road.at(s, lane_d - 0.2 * lane_w), 0.0, 0.4, 0.4, 0.75, 0.0, _ORANGE, LIGHT_NONE))
    x, y = road.at(s_zone + zone / 2, lane_d + 0.4)
    static += [(x, y, 0.0, 5.0, 2.4, 1.6, 0.0, (0.05, 0.75, 0.95), LIGHT_NONE),
               (x - 0.5, y, 0.0, 2.2, 2.0, 1.5, 1.6, (0.05, 0.7, 0.9), LIGHT_NONE)]
    s_taper = s_zone - 12.0 - ROAD_BEHIND_M
    moves, slow, stops = [], [], []
    if closure == "road":
        stops.append(Stop(s_taper - 3.0))
    elif road.lanes_forward > 1:
        moves = _lane_change(s_taper, road.lane_change_shift(lane), setting.style.cruise_speed)
    else:
        moves, slow = _swerve(s_taper, zone + 12.0, 0.95 * lane_w, setting.style.cruise_speed)
    return _world(setting, [road], _lane_route(road, lane), stops=stops,
                  moves=moves, slow_zones=slow, static=static)


def _debris(setting: _Setting) -> World:
    """Something lies in the ego's lane: go around it (into the next lane if there is one)."""
    rng = setting.rng
    road = _road(rng)
    lane = int(rng.integers(road.lanes_forward))
    s_debris = ROAD_BEHIND_M + setting.event_distance()
    offset = rng.uniform(-0.6, 0.6)
    x, y = road.at(s_debris, road.lane_center(lane) + offset)
    kind = rng.choice(["cargo", "mattress", "tire", "branch"])
    if kind == "cargo":
        static = [(x + rng.uniform(-1, 1), y + rng.uniform(-0.6, 0.6), rng.uniform(0, 3),
                   rng.uniform(0.6, 1.2), rng.uniform(0.5, 1.0), rng.uniform(0.4, 0.9), 0.0,
                   (0.25, 0.45, 0.6), LIGHT_NONE) for _ in range(4)]
    elif kind == "mattress":
        static = [(x, y, rng.uniform(0, 3), 2.0, 1.5, 0.35, 0.0, (0.92, 0.9, 0.88), LIGHT_NONE)]
    elif kind == "tire":
        static = [(x, y, 0.0, 0.75, 0.75, 0.3, 0.0, (0.05, 0.05, 0.05), LIGHT_NONE),
                  (x + 1.5, y - 0.3, 0.5, 1.2, 0.8, 0.5, 0.0, (0.6, 0.3, 0.1), LIGHT_NONE)]
    else:
        static = [(x, y, rng.uniform(0, 3), 3.0, 1.6, 0.9, 0.0, (0.15, 0.35, 0.2), LIGHT_NONE)]
    s_route = s_debris - ROAD_BEHIND_M - 1.5
    if road.lanes_forward > 1:
        moves, slow = _lane_change(s_route, road.lane_change_shift(lane), setting.style.cruise_speed), []
    else:
        moves, slow = _swerve(s_route - 2.0, 6.0, offset + 1.6 + EGO_HALF_WIDTH_M, setting.style.cruise_speed)
    return _world(setting, [road], _lane_route(road, lane),
                  moves=moves, slow_zones=slow, static=static)


def _crossing(setting: _Setting, road: Road, lane: int, s_cross: float, speed: float,
              parts: BoxSet) -> tuple[Agent, Stop]:
    """Someone crosses the road at arc length s_cross, timed to be on (or about to step onto) the
    road when the ego arrives; the ego yields, stopping before the crossing until they have left its lane."""
    rng = setting.rng
    side = 1.0 if rng.random() < 0.5 else -1.0  # +1: from the right curb to the left
    curb = (road.right_edge if side > 0 else road.left_edge) + 2.0
    far = (road.left_edge if side > 0 else road.right_edge) + 3.0
    arrive = (s_cross - ROAD_BEHIND_M) / setting.style.cruise_speed - LEAD_IN_S
    start = arrive - rng.uniform(1.5, 2.5)
    walked = np.minimum(np.clip(setting.clock - start, 0.0, None) * speed, curb + far)
    lateral = side * (walked - curb)
    agent = _agent_on_road(parts, road, np.full(len(lateral), s_cross), lateral,
                           np.zeros(len(lateral), dtype=bool), lead=False)
    agent.yaw[:] = road.line.headings[road.line.index(s_cross)] + side * math.pi / 2
    lane_far_edge = side * road.lane_center(lane) + road.lane_width / 2 + EGO_HALF_WIDTH_M
    clear = start + (lane_far_edge + curb) / speed + 0.5
    return agent, Stop(s_cross - ROAD_BEHIND_M - 2.5, active_from=start - 3.0, until=clear)


def _pedestrian_crossing(setting: _Setting) -> World:
    """A pedestrian (or two) walks over a marked crosswalk ahead; the ego stops and waits."""
    rng = setting.rng
    road = _road(rng, urban=True)
    lane = int(rng.integers(road.lanes_forward))
    s_cross = ROAD_BEHIND_M + setting.event_distance()
    agent, stop = _crossing(setting, road, lane, s_cross, rng.uniform(1.3, 1.5), _pedestrian(rng))
    agents = [agent]
    if rng.random() < 0.4:
        agents.append(dataclasses.replace(agent, parts=_pedestrian(rng), xy=agent.xy + (0.8, 0.5)))
    static = _gantry(road, s_cross - 2.0, (0.1, 0.85, 0.95), road.lanes_forward)
    return _world(setting, [road], _lane_route(road, lane), stops=[stop],
                  agents=agents, static=static, crosswalks=[Crosswalk(0, s_cross)])


def _cyclist_scenario(setting: _Setting) -> World:
    """A cyclist crosses at a bike crossing (the ego yields) or rides ahead in the ego's lane
    (the ego slows down behind them)."""
    rng = setting.rng
    road = _road(rng)
    lane = int(rng.integers(road.lanes_forward))
    route = _lane_route(road, lane)
    if rng.random() < 0.5:
        s_cross = ROAD_BEHIND_M + setting.event_distance()
        agent, stop = _crossing(setting, road, lane, s_cross, rng.uniform(3.5, 4.5), _cyclist(rng))
        return _world(setting, [road], route, stops=[stop], agents=[agent],
                      crosswalks=[Crosswalk(0, s_cross, bike=True)])
    v = setting.style.cruise_speed
    speed = min(rng.uniform(2.5, 5.0), 0.6 * v)
    # Start it where a cruising ego would catch up with it at a random time around the frames.
    s0 = ROAD_BEHIND_M + (v - speed) * (rng.uniform(0.5, setting.frames_span_s + 2.0) + LEAD_IN_S) + EGO_FRONT_M
    s = _travelled(np.full(len(setting.clock), speed), s0)
    lateral = np.full(len(s), road.lane_center(lane) - 0.25 * road.lane_width)
    agent = _agent_on_road(_cyclist(rng), road, s, lateral, np.zeros(len(s), dtype=bool))
    return _world(setting, [road], route, agents=[agent])


def _lead_vehicle(setting: _Setting) -> World:
    """The vehicle ahead in the ego's lane brakes to a stop, or a queue stands still ahead."""
    rng = setting.rng
    road = _road(rng)
    lane = int(rng.integers(road.lanes_forward))
    clock, v = setting.clock, setting.style.cruise_speed
    agents = []
    if rng.random() < 0.3:
        parts = _car(rng)
        length = float(parts.size[:, 0].max())
        gap = IDM_MIN_GAP_M + v * setting.style.time_headway  # the ego's steady following gap
        brake_at = rng.uniform(0.0, setting.frames_span_s + 2.0)
        speed = np.maximum(v - rng.uniform(2.5, 5.0) * np.maximum(clock - brake_at, 0.0), 0.0)
        s = _travelled(speed, ROAD_BEHIND_M + EGO_FRONT_M + gap + length / 2)
        agents.append(_agent_on_road(parts, road, s, np.full(len(s), road.lane_center(lane)), clock >= brake_at))
    else:
        s_queue = ROAD_BEHIND_M + setting.event_distance()
        for k in range(int(rng.integers(1, 4))):
            parts = _truck(rng, "box") if rng.random() < 0.3 else _car(rng)
            agents.append(_static_agent(parts, road.at(s_queue + 9.0 * k, road.lane_center(lane)), 0.0, clock))
    return _world(setting, [road], _lane_route(road, lane),
                  agents=agents)


def _cut_in(setting: _Setting) -> World:
    """A slower vehicle in the next lane pulls into the ego's lane just ahead of it."""
    rng = setting.rng
    road = _road(rng, lanes_forward=2)
    lane = int(rng.integers(2))
    clock, v = setting.clock, setting.style.cruise_speed
    speed = v * rng.uniform(0.55, 0.85)
    cut_at = rng.uniform(0.0, setting.frames_span_s + 1.0)
    # Where a cruising ego would have it `ahead` metres in front when it starts moving over.
    ahead = rng.uniform(6.0, 15.0) + EGO_FRONT_M
    s = _travelled(np.full(len(clock), speed), ROAD_BEHIND_M + (v - speed) * (cut_at + LEAD_IN_S) + ahead)
    u = np.clip((clock - cut_at) / rng.uniform(2.0, 3.5), 0.0, 1.0)
    lateral = road.lane_center(1 - lane) + road.lane_change_shift(1 - lane) * (0.5 - 0.5 * np.cos(np.pi * u))
    agent = _agent_on_road(_car(rng), road, s, lateral, np.zeros(len(s), dtype=bool))
    return _world(setting, [road], _lane_route(road, lane), agents=[agent])


def _stopped_vehicle(setting: _Setting) -> World:
    """On a multi-lane road a car or truck stands in the ego's lane: change lanes."""
    rng = setting.rng
    road = _road(rng, lanes_forward=2)
    lane = int(rng.integers(2))
    s_vehicle = ROAD_BEHIND_M + setting.event_distance()
    parts = _truck(rng, "box") if rng.random() < 0.6 else _car(rng)
    agent = _static_agent(parts, road.at(s_vehicle, road.lane_center(lane)), 0.0, setting.clock)
    moves = _lane_change(s_vehicle - ROAD_BEHIND_M - agent.length / 2, road.lane_change_shift(lane),
                         setting.style.cruise_speed)
    return _world(setting, [road], _lane_route(road, lane),
                  moves=moves, agents=[agent])


def _special_vehicle(setting: _Setting) -> World:
    """A fire truck or ambulance with lights flashing, or a school bus, stands in the ego's lane:
    change lanes on a multi-lane road, wait behind it on a single-lane one."""
    rng = setting.rng
    road = _road(rng)
    lane = int(rng.integers(road.lanes_forward))
    s_vehicle = ROAD_BEHIND_M + setting.event_distance()
    parts = _truck(rng, str(rng.choice(["fire", "ambulance", "bus"])))
    agent = _static_agent(parts, road.at(s_vehicle, road.lane_center(lane)), 0.0, setting.clock)
    s_rear = s_vehicle - ROAD_BEHIND_M - agent.length / 2
    moves, stops = [], []
    if road.lanes_forward > 1:
        moves = _lane_change(s_rear, road.lane_change_shift(lane), setting.style.cruise_speed)
    else:
        stops = [Stop(s_rear - 4.0)]
    return _world(setting, [road], _lane_route(road, lane),
                  moves=moves, stops=stops, agents=[agent])


# name -> (builder, cluster, share of sequences). Bends and junctions are frequent: they are what a
# low-resolution view shows best, and junction turns (60 % of junctions) make about 15 % of frames
# GO_LEFT or GO_RIGHT, the real val intent mix. Plain cruising is rare, and so are the events whose
# timing no camera can see coming (a cut-in, a lead vehicle that suddenly brakes).
SCENARIOS: dict[str, tuple[Callable[[_Setting], World], str, float]] = {
    "intersection": (_intersection, "Intersection", 0.27),
    "curve": (_curve, "Single-Lane Maneuvers", 0.30),
    "construction": (_construction, "Construction", 0.07),
    "debris": (_debris, "Foreign Object Debris", 0.04),
    "pedestrian": (_pedestrian_crossing, "Pedestrian", 0.07),
    "cyclist": (_cyclist_scenario, "Cyclist", 0.04),
    "lead_vehicle": (_lead_vehicle, "Single-Lane Maneuvers", 0.06),
    "cut_in": (_cut_in, "Cut-ins", 0.02),
    "stopped_vehicle": (_stopped_vehicle, "Multi-Lane Maneuvers", 0.05),
    "special_vehicle": (_special_vehicle, "Special Vehicles", 0.04),
    "cruise": (_cruise, "Others", 0.04),
}


# --- Dressing: buildings, trees, poles and oncoming traffic ---------------------------------------

def _off_road(world: World, boxes: BoxSet) -> np.ndarray:
    """(N,) whether each box's footprint (corners, edge midpoints and centre) keeps a metre clear
    of every road's pavement."""
    c, s = np.cos(boxes.yaw), np.sin(boxes.yaw)
    u = np.array([-0.5, 0.0, 0.5])
    du, dv = (g.ravel() for g in np.meshgrid(u, u))  # (9,) offsets in units of length / width
    along = du[None] * boxes.size[:, :1]
    across = dv[None] * boxes.size[:, 1:2]
    points = np.stack([boxes.center[:, :1] + c[:, None] * along - s[:, None] * across,
                       boxes.center[:, 1:] + s[:, None] * along + c[:, None] * across], axis=2)
    clear = np.ones(len(boxes), dtype=bool)
    for road in world.roads:
        arc, lateral = road.line.project(points.reshape(-1, 2))
        inside = ((arc > 0) & (arc < road.line.length) & (lateral < road.left_edge + 1.0)
                  & (lateral > -road.right_edge - 1.0))
        clear &= ~inside.reshape(points.shape[:2]).any(axis=1)
    return clear


def _dress(world: World, rng: np.random.Generator) -> None:
    """Line the roads with continuous walls: building rows (urban) or tree lines (rural), broken
    only where another road meets them, plus poles and oncoming traffic. Continuous walls are what
    makes a bend or a junction ahead visible from afar, even in a 16x16 thumbnail."""
    rows = []
    for road in world.roads:
        line = road.line
        for side in (-1.0, 1.0):
            edge = (road.right_edge if side < 0 else road.left_edge) + (SIDEWALK_M if road.urban else 2.0)
            s = rng.uniform(0.0, 10.0)
            while s < line.length:
                i = line.index(s)
                normal, heading = side * line.normals[i], line.headings[i]
                if road.urban:
                    length, depth, height = rng.uniform(8, 22), rng.uniform(8, 14), rng.uniform(6, 12)
                    albedo = tuple(rng.uniform(0.55, 0.7) * rng.uniform(0.95, 1.05, 3))
                else:
                    length, depth, height = rng.uniform(8, 20), rng.uniform(3, 6), rng.uniform(5, 8)
                    albedo = tuple(np.array([0.13, 0.35, 0.18]) * rng.uniform(0.9, 1.1))
                xy = line.points[line.index(s + length / 2)] + (edge + rng.uniform(1.0, 4.0) + depth / 2) * normal
                rows.append((*xy, heading, length, depth, height, 0.0, albedo, LIGHT_NONE))
                if road.urban and rng.random() < 0.3:
                    rows.append((*(line.points[i] + (edge - 0.8) * normal), 0.0, 0.15, 0.15, 5.0, 0.0,
                                 (0.4, 0.4, 0.4), LIGHT_NONE))
                elif not road.urban and rng.random() < 0.3:
                    rows += _tree(rng, *(line.points[i] + (edge - 0.5) * normal))
                s += length + rng.uniform(0.3, 2.0)
    boxes = BoxSet.of(rows)
    world.static = BoxSet.concat([world.static, boxes.subset(_off_road(world, boxes))])
    road = world.roads[0]
    if road.lanes_backward and not world.moves:
        for _ in range(int(rng.integers(0, 4))):
            s = _travelled(np.full(len(world.clock), -rng.uniform(6.0, 14.0)), ROAD_BEHIND_M + rng.uniform(40, 250))
            world.agents.append(_agent_on_road(_car(rng), road, np.clip(s, 0.0, road.line.length),
                                               np.full(len(s), -road.lane_center(0)),
                                               np.zeros(len(s), dtype=bool), reverse=True, lead=False))


def build_world(rng: np.random.Generator, frames_span_s: float) -> World:
    """A random world whose event falls within (or just after) frames 0 .. frames_span_s."""
    names = list(SCENARIOS)
    weights = np.array([SCENARIOS[n][2] for n in names])
    name = names[rng.choice(len(names), p=weights / weights.sum())]
    clock = -LEAD_IN_S + np.arange(int(round((LEAD_IN_S + frames_span_s + TAIL_S) / SIM_DT_S))) * SIM_DT_S
    setting = _Setting(rng, clock, random_style(rng), frames_span_s)
    builder, cluster, _ = SCENARIOS[name]
    world = builder(setting)
    world.scenario, world.cluster = name, cluster
    _dress(world, rng)
    return world
