"""Scene layout of a four-arm urban intersection and its moving agents.

World frame: x east, y north, z up, metres; the road surface is z = 0 and the four corner sidewalks
are raised by curbs. Agents follow lane routes (straight, left and right turns), crosswalks and a
bike lane at constant speed; they enter and leave the scene over time.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ROAD_HALF_WIDTH = 7.0  # m
SIDEWALK_HEIGHT = 0.15  # m
SCENE_HALF_EXTENT = 70.0  # m
CLASSES = ("car", "truck", "bus", "pedestrian", "cyclist")
CLASS_INDEX = {name: index for index, name in enumerate(CLASSES)}
# (length, width, height) in metres and speed range in m/s per class
CLASS_SIZE = {
    "car": (4.5, 1.85, 1.5),
    "truck": (8.0, 2.5, 3.3),
    "bus": (12.0, 2.55, 3.2),
    "pedestrian": (0.55, 0.55, 1.75),
    "cyclist": (1.8, 0.65, 1.7),
}
CLASS_SPEED = {
    "car": (9.0, 12.0),
    "truck": (7.0, 9.0),
    "bus": (6.5, 8.5),
    "pedestrian": (1.1, 1.6),
    "cyclist": (4.0, 6.0),
}
CLASS_MIX = {"car": 0.5, "truck": 0.1, "bus": 0.07, "pedestrian": 0.2, "cyclist": 0.13}


@dataclass(frozen=True)
class Box:
    """An oriented box standing on its base: center of the base (x, y, z0), size (l, w, h), yaw (rad)."""

    x: float
    y: float
    z0: float
    length: float
    width: float
    height: float
    yaw: float
    reflectivity: float
    color: tuple[int, int, int]  # BGR


@dataclass(frozen=True)
class Agent:
    identifier: int
    kind: str
    route: np.ndarray  # (P, 2) polyline, m
    cumulative: np.ndarray  # (P,) arc length at each vertex, m
    start_time: float  # s: when it is at the route start
    speed: float  # m/s
    size: tuple[float, float, float]
    reflectivity: float
    color: tuple[int, int, int]
    # a vehicle standing in a queue: it stands at arc length `hold_distance` (m) until `hold_until` (s), then drives
    hold_distance: float | None = None
    hold_until: float = 0.0

    def state(self, time: float) -> tuple[float, float, float] | None:
        """(x, y, yaw) at `time`, or None when the agent is not in the scene."""
        if self.hold_distance is not None:
            distance = self.hold_distance + max(0.0, time - self.hold_until) * self.speed
        else:
            distance = (time - self.start_time) * self.speed
        if distance < 0 or distance > self.cumulative[-1]:
            return None
        segment = int(np.clip(np.searchsorted(self.cumulative, distance) - 1, 0, len(self.route) - 2))
        start, end = self.route[segment], self.route[segment + 1]
        length = self.cumulative[segment + 1] - self.cumulative[segment]
        fraction = (distance - self.cumulative[segment]) / max(length, 1e-9)
        point = start + fraction * (end - start)
        heading = float(np.arctan2(end[1] - start[1], end[0] - start[0]))
        return float(point[0]), float(point[1]), heading


def ground_height(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Surface height (m) at world (x, y): raised sidewalks in the four corners."""
    return np.where((np.abs(x) > ROAD_HALF_WIDTH) & (np.abs(y) > ROAD_HALF_WIDTH), SIDEWALK_HEIGHT, 0.0)


def static_boxes() -> list[Box]:
    """Sidewalk slabs (curbs), building walls, poles and a bus shelter, shared by both sensors."""
    boxes: list[Box] = []
    half = (SCENE_HALF_EXTENT - ROAD_HALF_WIDTH) / 2
    middle = ROAD_HALF_WIDTH + half
    for sx in (-1, 1):
        for sy in (-1, 1):
            boxes.append(
                Box(
                    sx * middle,
                    sy * middle,
                    0.0,
                    2 * half,
                    2 * half,
                    SIDEWALK_HEIGHT,
                    0.0,
                    0.3,
                    (150, 155, 160),
                )
            )
    walls = [
        (24.0, 17.0, 18.0, 0.4, 6.0),
        (-26.0, 19.0, 22.0, 0.4, 8.0),
        (19.0, -25.0, 0.4, 16.0, 5.0),
        (30.0, 30.0, 12.0, 0.4, 7.0),
    ]
    for x, y, length, width, height in walls:
        boxes.append(Box(x, y, SIDEWALK_HEIGHT, length, width, height, 0.0, 0.45, (120, 130, 150)))
    for x, y in [(9.0, 9.0), (9.0, -9.0), (-9.0, 9.0), (16.0, 8.5), (8.5, 20.0), (-16.0, 8.5), (8.5, -16.0)]:
        boxes.append(Box(x, y, SIDEWALK_HEIGHT, 0.3, 0.3, 5.5, 0.0, 0.6, (90, 90, 95)))
    boxes.append(Box(14.0, -9.3, SIDEWALK_HEIGHT, 3.5, 1.4, 2.5, 0.0, 0.5, (80, 120, 90)))
    return boxes


def _arc(center: tuple[float, float], radius: float, start_deg: float, end_deg: float) -> np.ndarray:
    angles = np.radians(np.linspace(start_deg, end_deg, 12))
    return np.stack([center[0] + radius * np.cos(angles), center[1] + radius * np.sin(angles)], axis=1)


def _eastbound_routes() -> dict[str, np.ndarray]:
    """Routes entering from the west arm heading east; the other arms are rotations of these."""
    far = SCENE_HALF_EXTENT
    inner, outer, bike = -1.75, -5.0, -6.35
    right_center = (-ROAD_HALF_WIDTH - 2.0, -ROAD_HALF_WIDTH - 2.0)
    right_radius = right_center[1] - outer
    right = np.vstack([[[-far, outer]], _arc(right_center, abs(right_radius), 90, 0), [[outer, -far]]])
    left_center = (-ROAD_HALF_WIDTH, ROAD_HALF_WIDTH)
    left = np.vstack([[[-far, inner]], _arc(left_center, ROAD_HALF_WIDTH - inner, -90, 0), [[-inner, far]]])
    return {
        "straight_inner": np.array([[-far, inner], [far, inner]]),
        "straight_outer": np.array([[-far, outer], [far, outer]]),
        "right": right,
        "left": left,
        "bike": np.array([[-far, bike], [far, bike]]),
        "crosswalk": np.array([[-ROAD_HALF_WIDTH - 2.5, -30.0], [-ROAD_HALF_WIDTH - 2.5, 30.0]]),
    }


def _rotate(points: np.ndarray, quarter_turns: int) -> np.ndarray:
    angle = quarter_turns * np.pi / 2
    rotation = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
    return points @ rotation.T


LANE_OF = {
    "straight_inner": "inner",
    "left": "inner",
    "straight_outer": "outer",
    "right": "outer",
    "bike": "bike",
}


def _queued_agents(
    rng: np.random.Generator,
    base: dict[str, np.ndarray],
    count: int,
    release_s: float,
    lane_free_at: dict[tuple[int, str], float],
) -> list[Agent]:
    """`count` cars standing in queues at the four stop bars until `release_s`; the lanes they block are free
    for moving traffic after (lane_free_at, updated)."""
    agents: list[Agent] = []
    queue_length: dict[tuple[int, str], float] = {}
    for index in range(count):  # round robin over the arms' two straight lanes
        arm, name = index % 4, ("straight_inner", "straight_outer")[(index // 4) % 2]
        lane = (arm, LANE_OF[name])
        route = _rotate(base[name], arm)
        cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
        size = tuple(float(value * rng.uniform(0.92, 1.08)) for value in CLASS_SIZE["car"])
        ahead = queue_length.get(lane, 0.0)
        # the front bumper of the first car 1.5 m before the crosswalk; the route point is the car's centre
        stop = SCENE_HALF_EXTENT - ROAD_HALF_WIDTH - 5.0 - 1.5 - ahead - size[0] / 2
        queue_length[lane] = ahead + size[0] + 2.0
        speed = float(rng.uniform(8.0, 11.5))
        color = tuple(int(c) for c in rng.integers(30, 230, 3))
        agents.append(
            Agent(
                len(agents),
                "car",
                route,
                cumulative,
                -1e9,
                speed,
                (size[0], size[1], size[2]),
                float(rng.uniform(0.2, 0.8)),
                (color[0], color[1], color[2]),
                hold_distance=stop,
                hold_until=release_s,
            )
        )
        # moving traffic in a queued lane waits until the queue has driven off
        lane_free_at[lane] = max(lane_free_at.get(lane, -1e9), release_s + queue_length[lane] / speed + 1.0)
    return agents


def _arriving_agent(
    rng: np.random.Generator,
    base: dict[str, np.ndarray],
    identifier: int,
    time: float,
    lane_speed: dict[tuple[int, str], float],
    lane_free_at: dict[tuple[int, str], float],
) -> Agent:
    """One agent arriving at `time` (s): its class, arm, route, speed (one per lane) and start, which waits
    for the lane to be free (lane_speed and lane_free_at, updated)."""
    kind = str(rng.choice(CLASSES, p=[CLASS_MIX[c] for c in CLASSES]))
    arm = int(rng.integers(0, 4))
    if kind == "pedestrian":
        route = _rotate(base["crosswalk"], arm)
        if rng.random() < 0.5:
            route = route[::-1]
        speed = float(rng.uniform(*CLASS_SPEED[kind]))
        start = time
    else:
        if kind == "cyclist":
            name = "bike"
        else:
            name = str(
                rng.choice(["straight_inner", "straight_outer", "right", "left"], p=[0.35, 0.35, 0.15, 0.15])
            )
        lane = (arm, LANE_OF[name])
        route = _rotate(base[name], arm)
        if lane not in lane_speed:
            low, high = CLASS_SPEED["cyclist"] if name == "bike" else (8.0, 11.5)
            lane_speed[lane] = float(rng.uniform(low, high))
        speed = lane_speed[lane]
        length = CLASS_SIZE[kind][0]
        start = max(time, lane_free_at.get(lane, -1e9))
        lane_free_at[lane] = start + (length + 8.0) / speed + 1.0
    size = tuple(float(value * rng.uniform(0.92, 1.08)) for value in CLASS_SIZE[kind])
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(route, axis=0), axis=1))])
    color = tuple(int(c) for c in rng.integers(30, 230, 3))
    reflectivity = float(rng.uniform(0.2, 0.8))
    return Agent(
        identifier,
        kind,
        route,
        cumulative,
        start,
        speed,
        (size[0], size[1], size[2]),
        reflectivity,
        (color[0], color[1], color[2]),
    )


def make_agents(
    rng: np.random.Generator,
    duration_s: float,
    mean_objects: int,
    queued_vehicles: int = 0,
    queue_release_s: float = float("inf"),
) -> list[Agent]:
    """Agents whose schedule keeps about `mean_objects` in the scene over [0, duration_s], plus `queued_vehicles`
    cars standing in queues at the four stop bars from the start until `queue_release_s` (s), when they drive on
    (stopped traffic at a red light; inf: they stand through the whole recording). mean_objects 0: no moving
    traffic."""
    base = _eastbound_routes()
    lane_speed: dict[tuple[int, str], float] = {}
    lane_free_at: dict[tuple[int, str], float] = {}
    agents = _queued_agents(rng, base, queued_vehicles, queue_release_s, lane_free_at)
    if mean_objects <= 0:
        return agents
    preroll = 14.0
    # mean dwell of an agent in the scene (s), for the arrival rate that keeps mean_objects present
    mean_dwell = 13.0
    rate = mean_objects / mean_dwell
    time = -preroll
    while time < duration_s:
        time += float(rng.exponential(1.0 / rate))
        agents.append(_arriving_agent(rng, base, len(agents), time, lane_speed, lane_free_at))
    return agents


def agent_boxes(agents: list[Agent], time: float) -> list[tuple[Agent, Box]]:
    """The agents present at `time` with their boxes (base on the local surface)."""
    present = []
    for agent in agents:
        state = agent.state(time)
        if state is None:
            continue
        x, y, yaw = state
        z0 = float(ground_height(np.array(x), np.array(y)))
        length, width, height = agent.size
        present.append((agent, Box(x, y, z0, length, width, height, yaw, agent.reflectivity, agent.color)))
    return present


def ground_texture(resolution_m: float = 0.1) -> tuple[np.ndarray, np.ndarray]:
    """Top-view BGR texture of the road surface and its texture-pixel -> world (x, y) 3x3 map.

    Returns:
        (T, T, 3) uint8 image, and the (3, 3) affine from texture pixel (col, row, 1) to world (x, y, 1).
    """
    import cv2

    size = round(2 * SCENE_HALF_EXTENT / resolution_m)
    rng = np.random.default_rng(1234)
    grain = rng.normal(0, 9, (size, size)).astype(np.float32)
    grain = np.asarray(cv2.GaussianBlur(grain, (0, 0), 1.2), np.float32)
    texture = np.full((size, size, 3), 78, np.float32)
    texture += grain[..., None]
    coords = (np.arange(size) + 0.5) * resolution_m - SCENE_HALF_EXTENT
    x = coords[None, :]
    y = -coords[:, None]  # row 0 is the north edge

    def paint(mask: np.ndarray, value: float) -> None:
        texture[mask] = value + grain[mask][:, None]

    half = ROAD_HALF_WIDTH
    on_ew = np.abs(y) < half
    on_ns = np.abs(x) < half
    outside = np.abs(x) > 9.0
    # centre lines (double yellow approximated in grey), lane dashes, crosswalk stripes, stop bars
    paint(on_ew & outside & (np.abs(np.abs(y) - 0.15) < 0.08) & np.ones_like(x, bool), 190)
    paint(on_ns & (np.abs(y) > 9.0) & (np.abs(np.abs(x) - 0.15) < 0.08), 190)
    dash = np.floor(np.abs(x) / 3.0) % 2 == 0
    paint(on_ew & outside & dash & (np.abs(np.abs(y) - 3.5) < 0.07), 210)
    dash_ns = np.floor(np.abs(y) / 3.0) % 2 == 0
    paint(on_ns & (np.abs(y) > 9.0) & dash_ns & (np.abs(np.abs(x) - 3.5) < 0.07), 210)
    stripe_x = np.floor((x + 100.0) / 0.6) % 2 == 0
    stripe_y = np.floor((y + 100.0) / 0.6) % 2 == 0
    paint(on_ew & (np.abs(np.abs(x) - 9.5) < 1.5) & stripe_y & np.ones_like(x, bool), 220)
    paint(on_ns & (np.abs(np.abs(y) - 9.5) < 1.5) & stripe_x & np.ones_like(y, bool), 220)
    texture = np.clip(texture, 0, 255).astype(np.uint8)
    to_world = np.array(
        [
            [resolution_m, 0.0, -SCENE_HALF_EXTENT + 0.5 * resolution_m],
            [0.0, -resolution_m, SCENE_HALF_EXTENT - 0.5 * resolution_m],
            [0.0, 0.0, 1.0],
        ]
    )
    return texture, to_world


def texture_brightness(texture: np.ndarray, to_world: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Texture grey level (0-1) at world (x, y): lane markings are brighter (LiDAR intensity)."""
    inverse = np.linalg.inv(to_world)
    # to_world maps a texel's center: the texel holding (x, y) is the nearest center, not the one truncation gives
    # (that shifted the LiDAR's texture by half a texel against the camera's)
    col = np.clip(np.floor(inverse[0, 0] * x + inverse[0, 2] + 0.5).astype(np.int64), 0, texture.shape[1] - 1)
    row = np.clip(np.floor(inverse[1, 1] * y + inverse[1, 2] + 0.5).astype(np.int64), 0, texture.shape[0] - 1)
    return texture[row, col, 1].astype(np.float32) / 255.0
