"""Every message on the bus, as pydantic v2 models.

All models forbid unknown keys and carry ``v``, the schema version, checked by the codec before
validation. Stamps: ``Header.stamp`` is seconds on the producer's clock (sim time in lock-step,
wall time otherwise); ``Header.tick`` is the lock-step tick the message belongs to (-1 when the
producer runs on the wall clock); ``Header.episode`` keeps messages of different episodes apart.
Arrays travel as raw little-endian float32 bytes with their shape, validated for size and
finiteness once, on arrival.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

SCHEMA_VERSION = 1

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
XY = tuple[FiniteFloat, FiniteFloat]
XYYaw = tuple[FiniteFloat, FiniteFloat, FiniteFloat]
SHA256_HEX = r"^[0-9a-f]{64}$"


class Message(BaseModel):
    """Base of every bus message: strict keys, a schema version."""

    model_config = ConfigDict(extra="forbid", frozen=True, ser_json_bytes="base64", val_json_bytes="base64")
    v: int = SCHEMA_VERSION


class Header(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    stamp: FiniteFloat = Field(description="producer clock [s]")
    tick: int = Field(-1, ge=-1, description="lock-step tick, -1 on the wall clock")
    episode: int = Field(0, ge=0, description="episode counter, 0 outside episodes")
    frame_id: str = "map"
    sent_s: float = Field(
        0.0, description="host monotonic clock when the message was published [s]; 0: not stamped (benchmarks)"
    )
    work_ms: float = Field(0.0, ge=0.0, description="wall time its producer spent computing it [ms] (benchmarks)")


def _array_bytes(data: bytes, rows: int, cols: int, what: str, finite: bool = True) -> np.ndarray:
    expected = rows * cols * 4
    if len(data) != expected:
        raise ValueError(f"{what}: {len(data)} bytes for shape ({rows}, {cols}) float32, expected {expected}")
    array = np.frombuffer(data, dtype="<f4").reshape(rows, cols)
    if finite and not np.isfinite(array).all():
        raise ValueError(f"{what}: contains NaN or inf")
    return array


def array_to_bytes(array: np.ndarray) -> bytes:
    """Little-endian float32 bytes of an array (the wire form of clouds and grids)."""
    return np.ascontiguousarray(array, dtype="<f4").tobytes()


class Pose2D(Message):
    """Stamped planar pose (REP-103: x forward, y left, psi counter-clockwise) and body-frame velocity."""

    header: Header
    x: FiniteFloat
    y: FiniteFloat
    psi: FiniteFloat = Field(description="yaw in (-pi, pi] [rad]")
    vx: FiniteFloat = 0.0
    vy: FiniteFloat = 0.0
    omega: FiniteFloat = 0.0


class PointCloud(Message):
    """N x 3 float32 points in ``header.frame_id`` carried as raw bytes."""

    header: Header
    count: int = Field(ge=0, le=2_000_000)
    data: bytes

    @model_validator(mode="after")
    def _check_data(self) -> PointCloud:
        _array_bytes(self.data, self.count, 3, "cloud")
        return self

    @property
    def points(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype="<f4").reshape(self.count, 3)

    @classmethod
    def from_points(cls, header: Header, points: np.ndarray) -> PointCloud:
        points = np.asarray(points, dtype=np.float32).reshape(-1, 3)
        return cls(header=header, count=len(points), data=array_to_bytes(points))


class OccupancyGridMsg(Message):
    """Occupancy probabilities [iy, ix] of a square local grid; origin is its lower-left corner."""

    header: Header
    origin_x: FiniteFloat
    origin_y: FiniteFloat
    resolution: float = Field(gt=0.0)
    width: int = Field(ge=1, le=4096)
    height: int = Field(ge=1, le=4096)
    data: bytes

    @model_validator(mode="after")
    def _check_data(self) -> OccupancyGridMsg:
        probabilities = _array_bytes(self.data, self.height, self.width, "grid")
        if probabilities.size and (probabilities.min() < 0.0 or probabilities.max() > 1.0):
            raise ValueError("grid: probabilities outside [0, 1]")
        return self

    @property
    def prob(self) -> np.ndarray:
        return np.frombuffer(self.data, dtype="<f4").reshape(self.height, self.width)


class GraphNode(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    id: int
    x: FiniteFloat
    y: FiniteFloat
    frontier: bool = False


class GraphEdge(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    u: int
    v: int
    cost: float = Field(ge=0.0, allow_inf_nan=False)


class NavGraphMsg(Message):
    """Snapshot of the topological navigation graph and the route it currently proposes."""

    header: Header
    nodes: list[GraphNode] = []
    edges: list[GraphEdge] = []
    route: list[XY] = Field(default_factory=list, description="Dijkstra waypoints towards the goal")


class PathMsg(Message):
    """The A* path the MPC tracks, in the map frame."""

    header: Header
    points: list[XY]
    target: XY | None = None
    source: Literal["goal", "graph", "none", "recovery"] = "goal"
    reason: str = ""
    reverse: bool = Field(False, description="drive the path backwards, facing away from it (a recovery's back-up)")


class Goal(Message):
    """A navigation goal; a new ``goal_id`` replaces the previous goal (and releases graph waypoints).

    ``cancel`` drops goal ``goal_id`` (``navstack cancel``): the planner publishes no path, so
    the MPC and the tracker stop the robot, until a new goal arrives.
    """

    header: Header
    goal_id: int = Field(ge=0)
    x: FiniteFloat
    y: FiniteFloat
    tolerance_m: float = Field(0.5, gt=0.0, allow_inf_nan=False)
    yaw: FiniteFloat | None = Field(None, description="requested heading [rad]; shown, not yet tracked")
    cancel: bool = False


class MpcPlan(Message):
    """One MPC solve: predicted states and controls plus the solver's report."""

    header: Header
    dt: float = Field(gt=0.0)
    states: list[XYYaw]
    controls: list[XYYaw]
    reference: list[XYYaw] = []
    solve_ms: float = Field(ge=0.0, allow_inf_nan=False)
    iterations: int = Field(ge=0)
    status: str
    cost: float = Field(allow_inf_nan=False)
    success: bool
    held: bool = Field(False, description="a shifted previous plan standing in after a failed solve")
    scan_age_s: float = Field(0.0, ge=0.0, description="age of the cloud the plan avoided, at solve time [s]")
    path_age_s: float = Field(0.0, ge=0.0, description="age of the path the plan followed, at solve time [s]")


class VelocityCommand(Message):
    """Body-frame velocity command (what ROS calls cmd_vel)."""

    header: Header
    vx: FiniteFloat
    vy: FiniteFloat
    omega: FiniteFloat
    reason: str = Field("", description="why the command is zero, when it is a stop")
    intervention: Literal["", "slow", "stop"] = Field(
        "", description="what the collision monitor did to the tracker's command: '' passed unchanged"
    )


class Health(Message):
    """Periodic report of one service: loop rates, message counts, the last error.

    ``heartbeat`` counts turns of the service's main loop (and ticks of a running episode): a
    supervisor that sees it stand still while the process lives flags the service as hung. The
    supervisor's own report (service ``supervisor``) lists those in ``hung``.
    """

    service: str
    pid: int
    stamp: FiniteFloat
    uptime_s: float
    loop_hz: dict[str, float] = {}
    counts: dict[str, int] = {}
    bad_messages: int = 0
    last_error: str = ""
    heartbeat: int = Field(0, ge=0, description="main-loop turns since start")
    loop_counts: dict[str, int] = Field(default_factory=dict, description="runs of each loop since start")
    hung: list[str] = Field(default_factory=list, description="supervisor only: services flagged as hung")


class ProcessStatus(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    name: str
    pid: int | None = Field(description="None while the process is down")
    restarts: int = Field(ge=0)
    hung: bool = Field(False, description="its heartbeat stood still: killed, not yet beating again")


class SupervisorStatus(Message):
    """What the supervisor of a stack instance runs (the reply of ``<ns>/supervisor``)."""

    profile: str
    processes: list[ProcessStatus]


class Clock(Message):
    """Lock-step simulation clock: tick k at time t = k * dt.

    The sim's own wall-clock account of the tick rides along for ``navstack bench stack``: times
    are the host's monotonic clock [s], 0 when not measured. They describe the run, never the
    episode (nothing reads them to compute).
    """

    tick: int = Field(ge=0)
    t: FiniteFloat
    episode: int = Field(ge=0)
    started_s: float = Field(0.0, description="when the sim began this tick: the previous tick's cmd_vel arrived [s]")
    step_ms: float = Field(0.0, ge=0.0, description="physics step from the previous tick to this one [ms]")
    scan_ms: float = Field(0.0, ge=0.0, description="this tick's LiDAR scan, 0 without one [ms]")
    odom_sent_s: float = Field(0.0, description="when this tick's odometry was published [s]")
    cloud_sent_s: float = Field(0.0, description="when this tick's cloud was published, 0 without one [s]")
    sent_s: float = Field(0.0, description="when this clock message was published [s]")


class EpisodeStart(Message):
    """Sent by the sim before tick 0 of an episode so every service drops its state."""

    episode: int = Field(ge=1)
    world: str
    task: str
    seed: int
    lockstep: bool
    dt: float = Field(gt=0.0)
    start: XYYaw
    goals: list[XY]
    params_toml: str = Field("", description="StackParams as TOML for this episode; empty: keep")


class Ready(Message):
    """A service's answer to EpisodeStart: state dropped, params applied, waiting for tick 0."""

    service: str
    episode: int = Field(ge=1)
    error: str = ""


PLANT_NAMES = ("nominal", "perturbed")  # the sim's plant profiles (services.sim.plant.PLANTS)


class EpisodeRequest(Message):
    """Ask a sim to run one episode (query payload of the sim's episode queryable)."""

    world: str
    task: str
    seed: int = 0
    params_toml: str = Field("", description="StackParams as TOML, applied to the stack first")
    start: XYYaw | None = None
    goals: list[XY] | None = None
    record_trace: bool = True
    plant: str = Field(
        "nominal", min_length=1, description="plant profile the sim simulates (services.sim.plant: nominal, perturbed)"
    )


class EpisodeResult(Message):
    """What happened in an episode: the metrics of Table I and every input of the tuner's score."""

    episode: int
    world: str
    task: str
    seed: int
    success: bool
    collision: bool
    timed_out: bool
    stack_failure: str = Field("", description="non-empty when the stack stopped answering")
    goals_reached: int
    goal_count: int
    time_to_goal_s: float | None
    path_length_m: float
    elapsed_s: float
    d0: float
    d_remaining: float
    commands: list[XYYaw]
    scan_min_distances: list[float]
    mpc_solve_ms: list[float]
    mpc_cost: list[tuple[FiniteFloat, FiniteFloat]] = Field(
        default=[], description="(t [s], objective) of each accepted MPC plan, in order"
    )
    wall_s: float
    monitor_interventions: int = Field(0, ge=0, description="commands the collision monitor slowed or stopped")
    trajectory: list[tuple[float, float, float, float]] = Field(default=[], description="t, x, y, yaw")
    trajectory_digest: str = Field(
        pattern=SHA256_HEX, description="series_digest of the (t, x, y, yaw) of every tick, recorded or not"
    )
    command_digest: str = Field(pattern=SHA256_HEX, description="series_digest of the (vx, vy, omega) of every tick")
    min_clearance_m: float | None = Field(
        None, ge=0.0, description="least distance from the body to any solid during the run, true geometry [m]; cap 1"
    )
    clutter_metric: float | None = Field(
        None, ge=0.0, le=0.5, description="success * T_opt / clip(T, 2 T_opt, 8 T_opt) on a world with a proven route"
    )
    recoveries: int = Field(0, ge=0, description="recovery behaviours the stack started (RecoveryEvent) this episode")
    route_m: float | None = Field(
        None, gt=0.0, description="length of the task's ground-truth route for the default body [m]; None without one"
    )

    @property
    def solve_ms_mean(self) -> float:
        return float(np.mean(self.mpc_solve_ms)) if self.mpc_solve_ms else math.nan


class RecoveryEvent(Message):
    """A recovery behaviour started (no progress for a while); the sim counts them per episode.

    Publish it on ``<ns>/plan/recovery`` before the tick's own output, stamped with the tick's
    header, so that in lock-step it reaches the sim before the episode's last command.
    """

    header: Header
    behaviour: str = Field(min_length=1, description="what the stack does: back_up, turn, wait, replan, ...")
    reason: str = ""


class TuningJob(Message):
    """One trial on one scenario: what a farm worker slot runs."""

    job_id: str
    study: str
    trial: int = Field(ge=0)
    world: str
    task: str
    seed: int
    theta: dict[str, FiniteFloat]
    base_params_toml: str = ""
    plant: str = Field("nominal", min_length=1, description="plant profile of the episode (EpisodeRequest.plant)")
    record_trace: bool = Field(False, description="return the trajectory with the result")


class JobResult(Message):
    """A finished job: its episode result, or the error that kept it from running."""

    job_id: str
    worker: str
    result: EpisodeResult | None = None
    error: str = ""
    host: str = Field("", description="host name of the worker (re-runs on one host must agree exactly)")
