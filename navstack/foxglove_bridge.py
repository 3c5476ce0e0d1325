"""A stack instance as Foxglove sees it: recordings (MCAP) and a live WebSocket server.

The bridge subscribes to the stack's keys and logs, through the foxglove-sdk, to every sink of its own
context (an MCAP file, a WebSocket server, or both):

- Foxglove's well-known schemas, for the 3D panel: ``/<ns>/cloud`` (``foxglove.PointCloud``),
  ``/<ns>/grid`` (``foxglove.Grid``, the occupancy probability per cell), ``/<ns>/scene``
  (``foxglove.SceneUpdate``: entities ``footprint``, ``path`` (A*), ``prediction`` (MPC), ``graph``
  and ``goal``), ``/<ns>/tf`` (``foxglove.FrameTransform`` odom -> base_link) and ``/<ns>/log``
  (``foxglove.Log``, each new service error);
- every raw message as JSON with its JSON schema, on its Zenoh key (``nav/odom/pose``, ...).

The stack is map-free: its ``map`` frame is its odometry frame, drawn here as ``odom``.

Log time is the message's stamp: sim time in lock-step (each episode of a run continues one
second after the previous one ended, so a multi-task recording plays in order at real speed),
wall time in real time; a message without a stamp takes the newest one seen.

The bridge subscribes to a key only while some sink wants a channel made from it (``has_sinks``,
checked every 0.25 s): a WebSocket server without a client receives nothing but the services'
health (1 Hz each), and the lock-step never waits for the bridge.
With ``ClientPublish``, a Foxglove client may publish a pose (``geometry_msgs/PoseStamped`` JSON,
as the 3D panel's goal tool sends it) on a topic ending in ``goal_pose`` or ``goal``: it becomes a
``Goal`` on ``<ns>/goal``.
"""

from __future__ import annotations

import contextlib
import json
import math
import queue
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import foxglove
import zenoh
from foxglove.channels import (
    FrameTransformChannel,
    GridChannel,
    LogChannel,
    PointCloudChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    FrameTransform,
    Grid,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneUpdate,
    SpherePrimitive,
    Timestamp,
    Vector2,
    Vector3,
)

from navstack.stack import client_session
from navstack.topics import model_of, topic_models
from shared.footprint import Footprint
from shared.schemas import (
    Goal,
    Header,
    Health,
    Message,
    MessageError,
    MpcPlan,
    NavGraphMsg,
    OccupancyGridMsg,
    PathMsg,
    Pose2D,
    StackKeys,
    decode,
    encode,
)
from shared.schemas import PointCloud as StackCloud

WORLD_FRAME = "odom"
BODY_FRAME = "base_link"
EPISODE_GAP_NS = 1_000_000_000  # between the episodes of one recording
SINK_CHECK_S = 0.25  # how often the set of keys with a subscribed sink is refreshed
LINE_Z_M = 0.05  # lines drawn just above the floor [m]

_FLOAT32 = PackedElementFieldNumericType.Float32
_WHITE = Color(r=1.0, g=1.0, b=1.0, a=1.0)
_COLORS = {
    "footprint": _WHITE,
    "margin": Color(r=0.7, g=0.7, b=0.7, a=0.6),
    "path": Color(r=0.1, g=0.9, b=0.3, a=1.0),
    "prediction": Color(r=1.0, g=0.55, b=0.0, a=1.0),
    "graph": Color(r=0.2, g=0.8, b=0.9, a=0.8),
    "frontier": Color(r=0.6, g=0.6, b=0.1, a=1.0),
    "goal": Color(r=0.2, g=0.4, b=1.0, a=0.8),
}


# --- conversions (pure) ------------------------------------------------------------------------


def timestamp(stamp_s: float) -> Timestamp:
    sec = math.floor(stamp_s)
    return Timestamp(sec, min(int(round((stamp_s - sec) * 1e9)), 999_999_999))


def _quaternion(yaw: float) -> Quaternion:
    return Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2.0), w=math.cos(yaw / 2.0))


def _pose(x: float = 0.0, y: float = 0.0, z: float = 0.0, yaw: float = 0.0) -> Pose:
    return Pose(position=Vector3(x=x, y=y, z=z), orientation=_quaternion(yaw))


def cloud_message(cloud: StackCloud) -> PointCloud:
    """The LiDAR returns as packed float32 x, y, z (the wire bytes as they are)."""
    return PointCloud(
        timestamp=timestamp(cloud.header.stamp),
        frame_id=WORLD_FRAME,
        pose=_pose(),
        point_stride=12,
        fields=[PackedElementField(name=n, offset=4 * i, type=_FLOAT32) for i, n in enumerate("xyz")],
        data=cloud.data,
    )


def grid_message(grid: OccupancyGridMsg) -> Grid:
    """The occupancy probabilities, row-major from the grid's lower-left corner."""
    return Grid(
        timestamp=timestamp(grid.header.stamp),
        frame_id=WORLD_FRAME,
        pose=_pose(grid.origin_x, grid.origin_y),
        column_count=grid.width,
        cell_size=Vector2(x=grid.resolution, y=grid.resolution),
        row_stride=4 * grid.width,
        cell_stride=4,
        fields=[PackedElementField(name="probability", offset=0, type=_FLOAT32)],
        data=grid.data,
    )


def transform_message(pose: Pose2D) -> FrameTransform:
    return FrameTransform(
        timestamp=timestamp(pose.header.stamp),
        parent_frame_id=WORLD_FRAME,
        child_frame_id=BODY_FRAME,
        translation=Vector3(x=pose.x, y=pose.y, z=0.0),
        rotation=_quaternion(pose.psi),
    )


def _line(points: Any, color: str, kind: LinePrimitiveLineType = LinePrimitiveLineType.LineStrip) -> LinePrimitive:
    return LinePrimitive(
        type=kind,
        pose=_pose(),
        thickness=2.0,
        scale_invariant=True,
        points=[Point3(x=float(p[0]), y=float(p[1]), z=LINE_Z_M) for p in points],
        color=_COLORS[color],
    )


def _entity(entity_id: str, header_stamp: float, frame: str = WORLD_FRAME, **primitives: Any) -> SceneEntity:
    return SceneEntity(
        timestamp=timestamp(header_stamp),
        frame_id=frame,
        id=entity_id,
        frame_locked=frame == BODY_FRAME,
        **primitives,
    )


def footprint_entity(footprint: Footprint, stamp_s: float) -> SceneEntity:
    """The body rectangle and its safety margin, fixed to base_link."""
    bare = footprint.corners((0.0, 0.0, 0.0))
    grown = Footprint(footprint.length_m + 2 * footprint.margin_m, footprint.width_m + 2 * footprint.margin_m, 0.0)
    lines = [_line(bare, "footprint", LinePrimitiveLineType.LineLoop)]
    if footprint.margin_m > 0.0:
        lines.append(_line(grown.corners((0.0, 0.0, 0.0)), "margin", LinePrimitiveLineType.LineLoop))
    return _entity("footprint", stamp_s, BODY_FRAME, lines=lines)


def path_entity(path: PathMsg) -> SceneEntity:
    return _entity("path", path.header.stamp, lines=[_line(path.points, "path")] if path.points else [])


def prediction_entity(plan: MpcPlan) -> SceneEntity:
    return _entity("prediction", plan.header.stamp, lines=[_line(plan.states, "prediction")] if plan.states else [])


def graph_entity(graph: NavGraphMsg) -> SceneEntity:
    """Nodes as spheres (frontiers in their own colour), edges as one line list."""
    nodes = {n.id: n for n in graph.nodes}
    ends = [
        p
        for e in graph.edges
        if e.u in nodes and e.v in nodes
        for p in ((nodes[e.u].x, nodes[e.u].y), (nodes[e.v].x, nodes[e.v].y))
    ]
    spheres = [
        SpherePrimitive(
            pose=_pose(n.x, n.y, LINE_Z_M),
            size=Vector3(x=0.2, y=0.2, z=0.2),
            color=_COLORS["frontier" if n.frontier else "graph"],
        )
        for n in graph.nodes
    ]
    lines = [_line(ends, "graph", LinePrimitiveLineType.LineList)] if ends else []
    return _entity("graph", graph.header.stamp, lines=lines, spheres=spheres)


def goal_update(goal: Goal) -> SceneUpdate:
    """The goal as a disc of its tolerance; a cancel deletes it."""
    if goal.cancel:
        return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=timestamp(goal.header.stamp), id="goal")])
    size = 2.0 * goal.tolerance_m
    disc = SpherePrimitive(
        pose=_pose(goal.x, goal.y, LINE_Z_M), size=Vector3(x=size, y=size, z=0.05), color=_COLORS["goal"]
    )
    return SceneUpdate(entities=[_entity("goal", goal.header.stamp, spheres=[disc])])


def log_message(health: Health, log_time_ns: int) -> Log:
    return Log(
        timestamp=Timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000),
        level=LogLevel.Warning,
        message=health.last_error,
        name=health.service,
    )


def goal_from_pose_json(data: bytes, tolerance_m: float = 0.5) -> Goal:
    """A Goal from a JSON PoseStamped (``{"pose": {"position": ..., "orientation": ...}}``) or Pose;
    ValueError when it is neither."""
    try:
        message = json.loads(data)
        pose = message.get("pose", message)
        position, q = pose["position"], pose.get("orientation", {})
        x, y = float(position["x"]), float(position["y"])
        yaw = 2.0 * math.atan2(float(q.get("z", 0.0)), float(q.get("w", 1.0)))
    except (ValueError, TypeError, KeyError, AttributeError) as error:
        raise ValueError(f"not a JSON pose: {error}") from None
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
        raise ValueError("pose is not finite")
    return Goal(
        header=Header(stamp=time.time(), frame_id="map"),
        goal_id=time.time_ns() // 1_000_000,
        x=x,
        y=y,
        yaw=math.remainder(yaw, 2.0 * math.pi),
        tolerance_m=tolerance_m,
    )


class LogClock:
    """Log times [ns]: the message's stamp, lock-step episodes laid one after the other."""

    def __init__(self) -> None:
        self._offsets: dict[int, int] = {}
        self.newest_ns = 0

    def log_time(self, header: Header | None) -> int:
        if header is None:
            return self.newest_ns
        stamp_ns = int(round(header.stamp * 1e9))
        if header.tick >= 0:  # lock-step: sim time, restarting at 0 each episode
            if header.episode not in self._offsets:
                self._offsets[header.episode] = self.newest_ns + EPISODE_GAP_NS if self._offsets else 0
            stamp_ns += self._offsets[header.episode]
        self.newest_ns = max(self.newest_ns, stamp_ns)
        return stamp_ns


# --- the bridge ----------------------------------------------------------------------------------


class _GoalListener(foxglove.websocket.ServerListener):
    """Client-published poses on a goal topic become Goals on the bus."""

    def __init__(self, publish: Callable[[Goal], None]) -> None:
        self._publish = publish
        self._topics: dict[tuple[int, int], str] = {}

    def on_client_advertise(self, client: foxglove.websocket.Client, channel: foxglove.websocket.ClientChannel) -> None:
        self._topics[(client.id, channel.id)] = channel.topic

    def on_client_unadvertise(self, client: foxglove.websocket.Client, client_channel_id: int) -> None:
        self._topics.pop((client.id, client_channel_id), None)

    def on_message_data(self, client: foxglove.websocket.Client, client_channel_id: int, data: bytes) -> None:
        topic = self._topics.get((client.id, client_channel_id), "")
        if topic.rstrip("/").endswith(("goal_pose", "goal")):
            with contextlib.suppress(ValueError):  # a malformed client pose never reaches the stack
                self._publish(goal_from_pose_json(data))


class FoxgloveBridge:
    """Logs one stack instance to the sinks of its own Foxglove context (see the module doc)."""

    def __init__(self, session: zenoh.Session, keys: StackKeys, footprint: Footprint) -> None:
        """``session`` is the bridge's own (closed with it): Foxglove is one identity on the router."""
        self.context = foxglove.Context()
        self._session = session
        self._keys = keys
        self._footprint = footprint
        self._clock = LogClock()
        self._errors: dict[str, str] = {}
        self._sinks: list[Any] = []
        self._server: Any = None
        prefix = f"/{keys.namespace}"
        self.cloud = PointCloudChannel(f"{prefix}/cloud", context=self.context)
        self.grid = GridChannel(f"{prefix}/grid", context=self.context)
        self.scene = SceneUpdateChannel(f"{prefix}/scene", context=self.context)
        self.tf = FrameTransformChannel(f"{prefix}/tf", context=self.context)
        self.log = LogChannel(f"{prefix}/log", context=self.context)
        self._derived: dict[str, list[Any]] = {
            keys.cloud: [self.cloud],
            keys.grid: [self.grid],
            keys.pose: [self.tf, self.scene],
            keys.path: [self.scene],
            keys.plan: [self.scene],
            keys.graph: [self.scene],
            keys.goal: [self.scene],
        }
        # The fixed keys' raw channels exist from the start, so clients see them advertised; a
        # service's health and ready keys get theirs when first heard.
        self._raw = {key: self._new_raw(key, model) for key, model in topic_models(keys).items()}
        self._lock = threading.Lock()
        self._subscribers: dict[str, Any] = {}  # fixed key -> Zenoh subscriber, while a sink wants it
        self._queue: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._drain, name="foxglove", daemon=True)
        self._thread.start()
        self._always = [session.declare_subscriber(k, self._on_sample) for k in (keys.health_all, keys.ready_all)]

    # --- sinks ----------------------------------------------------------------------------------

    def record(self, path: Path) -> None:
        """Write everything to an MCAP file (overwritten) until close()."""
        path.parent.mkdir(parents=True, exist_ok=True)
        self._sinks.append(foxglove.open_mcap(path, allow_overwrite=True, context=self.context))
        self._refresh()  # subscribe at once: the recording starts with the first message

    def serve(self, host: str, port: int) -> int:
        """Serve live on ws://host:port (0: any free port); returns the port."""
        self._server = foxglove.start_server(
            name=f"navstack {self._keys.namespace}",
            host=host,
            port=port,
            context=self.context,
            capabilities=[foxglove.Capability.ClientPublish],
            supported_encodings=["json"],
            server_listener=_GoalListener(self._publish_goal),
        )
        return int(self._server.port)

    def _publish_goal(self, goal: Goal) -> None:
        self._session.put(self._keys.goal, encode(goal))

    # --- data path -----------------------------------------------------------------------------

    def _new_raw(self, key: str, model: type[Message]) -> foxglove.Channel:
        schema = foxglove.Schema(
            name=model.__name__, encoding="jsonschema", data=json.dumps(model.model_json_schema()).encode()
        )
        return foxglove.Channel(key, schema=schema, message_encoding="json", context=self.context)

    def _consumers(self, key: str) -> list[Any]:
        """The Foxglove channels logged from ``key`` besides its raw channel."""
        if key.startswith(self._keys.health("")):
            return [self.log]
        return self._derived.get(key, [])

    def _has_sinks(self, key: str) -> bool:
        raw = self._raw.get(key)
        return (raw is not None and raw.has_sinks()) or any(c.has_sinks() for c in self._consumers(key))

    def _refresh(self) -> None:
        """Subscribe to each fixed key while some sink wants it, and only then: without a client
        the server receives nothing but the services' health."""
        with self._lock:
            for key in list(self._raw):
                if key.startswith((self._keys.health(""), self._keys.ready(""))):
                    continue
                wanted = self._has_sinks(key)
                if wanted and key not in self._subscribers:
                    self._subscribers[key] = self._session.declare_subscriber(key, self._on_sample)
                elif not wanted and key in self._subscribers:
                    self._subscribers.pop(key).undeclare()

    def _on_sample(self, sample: zenoh.Sample) -> None:
        self._queue.put((str(sample.key_expr), sample.payload.to_bytes()))

    def _drain(self) -> None:
        refreshed = time.monotonic()
        while True:
            try:
                item = self._queue.get(timeout=SINK_CHECK_S)
            except queue.Empty:
                item = ("", b"")
            if item is None:
                return
            if time.monotonic() - refreshed >= SINK_CHECK_S:
                refreshed = time.monotonic()
                self._refresh()
            key, payload = item
            model = model_of(self._keys, key) if key else None
            if model is None:
                continue
            raw = self._raw.get(key)
            if raw is None:
                raw = self._raw[key] = self._new_raw(key, model)
            if not self._has_sinks(key):
                continue
            try:
                message = decode(payload, model, key)
            except MessageError:
                continue  # a bad payload is the producer's error, counted there; the record goes on
            log_time = self._clock.log_time(getattr(message, "header", None))
            if raw.has_sinks():
                raw.log(message.model_dump_json().encode(), log_time=log_time)
            self._log_foxglove(key, message, log_time)

    def _log_foxglove(self, key: str, message: Message, log_time: int) -> None:
        keys = self._keys
        if isinstance(message, Health):
            if message.last_error and message.last_error != self._errors.get(message.service):
                self.log.log(log_message(message, log_time), log_time=log_time)
            self._errors[message.service] = message.last_error
        elif key == keys.cloud and isinstance(message, StackCloud) and self.cloud.has_sinks():
            self.cloud.log(cloud_message(message), log_time=log_time)
        elif key == keys.grid and isinstance(message, OccupancyGridMsg) and self.grid.has_sinks():
            self.grid.log(grid_message(message), log_time=log_time)
        elif key == keys.pose and isinstance(message, Pose2D) and self.tf.has_sinks():
            self.tf.log(transform_message(message), log_time=log_time)
        elif not self.scene.has_sinks():
            return
        elif isinstance(message, PathMsg):
            footprint = footprint_entity(self._footprint, message.header.stamp)
            self.scene.log(SceneUpdate(entities=[path_entity(message), footprint]), log_time=log_time)
        elif isinstance(message, MpcPlan):
            self.scene.log(SceneUpdate(entities=[prediction_entity(message)]), log_time=log_time)
        elif isinstance(message, NavGraphMsg):
            self.scene.log(SceneUpdate(entities=[graph_entity(message)]), log_time=log_time)
        elif isinstance(message, Goal):
            self.scene.log(goal_update(message), log_time=log_time)

    def close(self) -> None:
        """Stop listening, log what is queued, finish the MCAP file and stop the server."""
        with self._lock:
            for subscriber in [*self._subscribers.values(), *self._always]:
                subscriber.undeclare()
            self._subscribers.clear()
        self._queue.put(None)
        self._thread.join(timeout=30)
        for sink in self._sinks:
            sink.close()
        if self._server is not None:
            self._server.stop()
        self._session.close()


def open_bridge(args: Any, keys: StackKeys, footprint: Footprint, connect: str) -> FoxgloveBridge | None:
    """The bridge a command's ``--record`` / ``--foxglove`` options ask for (None: neither)."""
    record: Path | None = getattr(args, "record", None)
    if record is None and args.foxglove is None:
        return None
    secrets: Path | None = getattr(args, "secrets", None)  # navstack up/run --secrets: log in as foxglove
    config = args.foxglove_zenoh_config or (secrets / "stack" / "foxglove.json5" if secrets else None)
    bridge = FoxgloveBridge(client_session(connect, config), keys, footprint)
    if record is not None:
        bridge.record(record)
    if args.foxglove is not None:
        port = bridge.serve(args.foxglove_host, args.foxglove)
        print(
            f"Foxglove: open ws://{args.foxglove_host}:{port} (Open connection > Foxglove WebSocket)", file=sys.stderr
        )
    return bridge
