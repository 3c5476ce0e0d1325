"""Stack parameters: one validated file for every tunable and fixed number of the stack.

The 11 tunable MPC weights (theta in the paper, section III.E) live in ``[mpc]`` beside the
fixed MPC settings; grid, planner, tracker and robot limits have sections of their own.
Every model forbids unknown keys so that a typo in a params file is an error naming the key,
never a silent default. ``TUNABLE_BOUNDS`` is the search space the tuner samples from; the
same bounds validate a params file, so a tuned theta always loads.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path
from typing import Literal

import tomli_w
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from shared.footprint import Footprint

# Search bounds of the 11 tunable parameters: the ones the paper's authors used or documented.
# log=True marks ranges that span more than a decade: the tuner samples those in log space.
TUNABLE_BOUNDS: dict[str, tuple[float, float, bool]] = {
    "Q_x": (50.0, 500.0, False),
    "Q_y": (50.0, 500.0, False),
    "Q_psi": (0.01, 15.0, True),
    "Q_T": (20.0, 300.0, False),
    "R_vx": (0.1, 3.0, True),
    "R_vy": (0.1, 3.0, True),
    "R_omega": (0.1, 3.0, True),
    "R_jerk": (0.1, 5.0, True),
    "W_obs": (50.0, 400.0, False),
    "alpha_obs": (1.0, 8.0, False),
    "r_obs": (0.35, 0.85, False),
}
TUNABLE_NAMES: tuple[str, ...] = tuple(TUNABLE_BOUNDS)


class ParamsError(ValueError):
    """A params file that cannot be read or fails validation; the message names file and key."""


class _Section(BaseModel):
    # allow_inf_nan=False: a NaN passes every bound (all comparisons are false) and an inf passes
    # every one-sided bound, so without it ``grid.ground_z_m = nan`` or ``limits.vx_max = inf`` load.
    model_config = ConfigDict(extra="forbid", validate_default=True, frozen=True, allow_inf_nan=False)


class MpcParams(_Section):
    """Nonlinear MPC (eqs. 11-15): the 11 tunable weights and the fixed problem settings."""

    Q_x: float = Field(200.0, description="position tracking weight, x [1/m^2]")
    Q_y: float = Field(200.0, description="position tracking weight, y [1/m^2]")
    Q_psi: float = Field(1.0, description="yaw tracking weight [1/rad^2]")
    Q_T: float = Field(100.0, description="terminal weight multiplier: Q_T * Q on the last state")
    R_vx: float = Field(1.0, description="control effort weight on vx [s^2/m^2]")
    R_vy: float = Field(1.0, description="control effort weight on vy [s^2/m^2]")
    R_omega: float = Field(0.5, description="control effort weight on omega [s^2/rad^2]")
    R_jerk: float = Field(0.5, description="weight on ||u_k - u_{k-1}||^2")
    W_obs: float = Field(200.0, description="sigmoid barrier height W")
    alpha_obs: float = Field(4.0, description="sigmoid barrier steepness alpha [1/m]")
    r_obs: float = Field(0.55, description="sigmoid barrier safety radius r [m]")

    horizon: int = Field(50, ge=2, le=200, description="prediction steps N")
    dt: float = Field(0.1, gt=0.0, le=1.0, description="prediction step [s]")
    n_obstacles: int = Field(12, ge=1, le=64, description="M nearest LiDAR returns in the barrier")
    obstacle_radius_m: float = Field(3.0, gt=0.0, description="search radius for barrier points [m]")
    v_ref: float = Field(0.6, gt=0.0, le=2.0, description="reference cruise speed along the path [m/s]")
    ref_max_lead_m: float = Field(
        1.0, ge=0.0, description="how far the advancing reference start may run ahead of the closest path point [m]"
    )
    solver: Literal["ipopt", "rti"] = Field("ipopt", description="full IPOPT solve or one SQP step per tick")
    max_iter: int = Field(100, ge=1, le=1000, description="IPOPT iteration cap")
    failure_hold_s: float = Field(0.5, ge=0.0, description="how long a shifted plan may stand in after a failure [s]")
    footprint_discs: int = Field(3, ge=1, le=8, description="discs covering the body in the clearance constraint")
    clearance_steps: int = Field(
        10, ge=1, le=200, description="predicted states 1..K whose footprint clearance is constrained"
    )
    clearance_planes: int = Field(2, ge=1, le=16, description="half-planes per disc and state in the constraint")
    clearance_penalty: float = Field(
        1.0e4, gt=0.0, description="exact-penalty (L1) weight of the clearance slack [1/m]"
    )
    slow_clearance_m: float = Field(
        0.45, gt=0.0, le=5.0, description="footprint clearance from which the full speed box applies [m]"
    )
    v_tight: float = Field(0.25, gt=0.0, le=2.0, description="|vx| cap at a clearance of the margin [m/s]")
    vy_tight: float = Field(0.1, ge=0.0, le=2.0, description="|vy| cap at a clearance of the margin [m/s]")
    mover_yield_s: float = Field(
        1.0, ge=0.0, le=3.0, description="a moving return also holds the stretch it walks this long ahead [s]"
    )

    @model_validator(mode="after")
    def _check_tunable_bounds(self) -> MpcParams:
        for name, (low, high, _) in TUNABLE_BOUNDS.items():
            value = getattr(self, name)
            if not (math.isfinite(value) and low <= value <= high):
                raise ValueError(f"mpc.{name} = {value!r} is outside its bounds [{low}, {high}]")
        return self

    def theta(self) -> dict[str, float]:
        """The 11 tunable values, in ``TUNABLE_NAMES`` order."""
        return {name: float(getattr(self, name)) for name in TUNABLE_NAMES}


class GridParams(_Section):
    """Local Gaussian occupancy grid (eq. 6) and the cloud filters in front of it."""

    half_width_m: float = Field(5.0, gt=0.5, le=50.0, description="h_w: the grid is 2*h_w on a side [m]")
    resolution_m: float = Field(
        0.1,
        gt=0.01,
        le=2.0,
        description="Delta, cell side [m]; the paper's 0.25 m cells close the 0.5 m gaps a 0.31 m wide body passes",
    )
    sigma_m: float = Field(0.05, gt=0.0, le=2.0, description="Gaussian spread sigma [m]")
    inflation_m: float = Field(
        Footprint().inscribed_radius_m + Footprint().margin_m,
        ge=0.0,
        le=2.0,
        description="hard core r_c: the footprint's inscribed radius plus margin (set from [robot] unless given) [m]",
    )
    p_thresh: float = Field(0.45, gt=0.0, lt=1.0, description="hard obstacle threshold on P(c)")
    bridge_gap_m: float = Field(
        Footprint().width_m + 2 * Footprint().margin_m,
        ge=0.0,
        le=2.0,
        description="join returns closer than this: the body's width plus margins (from [robot] unless given) [m]",
    )
    bridge_angle_deg: float = Field(
        4.0, ge=0.0, le=30.0, description="...and returns up to bridge_max_m apart within this bearing [deg]"
    )
    bridge_max_m: float = Field(1.2, ge=0.0, le=5.0, description="longest join by bearing [m]")
    memory_s: float = Field(
        1.0, ge=0.0, le=10.0, description="returns are remembered this long unless seen through [s]"
    )
    memory_bearing_deg: float = Field(1.0, gt=0.0, le=10.0, description="bearing bin of the see-through test [deg]")
    memory_clear_m: float = Field(0.3, ge=0.0, description="a newer return this much farther clears an old one [m]")
    ground_z_m: float = Field(0.05, description="returns below this height are ground [m]")
    max_z_m: float = Field(1.5, description="returns above this height are ignored [m]")
    self_radius_m: float = Field(
        Footprint().inscribed_radius_m,
        ge=0.0,
        description="returns nearer are the robot's own body: its inscribed radius (from [robot] unless given) [m]",
    )
    max_range_m: float = Field(15.0, gt=0.0, description="returns farther than this are dropped [m]")


class GraphParams(_Section):
    """Persistent topological navigation graph."""

    node_spacing_m: float = Field(1.5, gt=0.1, description="a new node once the robot is this far from all nodes [m]")
    edge_radius_m: float = Field(4.0, gt=0.1, description="line-of-sight edges to nodes within this range [m]")
    frontier_spacing_m: float = Field(1.0, gt=0.1, description="spacing of frontier nodes on the grid edge [m]")
    w_obs: float = Field(5.0, ge=0.0, description="edge cost = length * (1 + w_obs * mean P along the edge)")
    frontier_switch_m: float = Field(
        1.0, ge=0.0, description="the route keeps its frontier unless another scores this much better [m]"
    )
    period_s: float = Field(0.5, gt=0.0, description="graph update period [s]")


class PlannerParams(_Section):
    """Rolling-horizon A* (eqs. 7-10)."""

    period_s: float = Field(1.0, gt=0.0, description="replanning period [s]")
    w_obs: float = Field(5.0, ge=0.0, description="soft obstacle weight in the edge cost")
    resample_m: float = Field(0.20, gt=0.0, description="path resampling spacing [m]")
    smooth_width: int = Field(5, ge=1, description="moving-average window (odd) in samples")
    waypoint_reached_m: float = Field(1.0, gt=0.0, description="graph waypoints this close count as reached [m]")
    centre_clearance_m: float = Field(
        0.5, ge=0.0, description="path samples nearer a hard cell than this move away from it [m]"
    )
    centre_max_shift_m: float = Field(0.2, ge=0.0, le=1.0, description="...by at most this [m]")
    goal_margin_m: float = Field(
        1.5, ge=0.0, description="a goal this close outside the grid is planned to before the graph (eq. 7) [m]"
    )
    footprint_w: float = Field(
        4.0, ge=0.0, description="step cost added at the inscribed core, falling to 0 at the circumscribed radius"
    )
    unseen_w: float = Field(1.0, ge=0.0, description="step cost added to cells the robot cannot see past a hard cell")
    keep_route_w: float = Field(
        0.5, ge=0.0, description="step cost added to cells farther than keep_route_m from the current path"
    )
    keep_route_m: float = Field(0.5, ge=0.0, description="...the corridor round the current path, free of it [m]")
    recovery_after_s: float = Field(
        5.0, gt=0.0, description="recover when the robot has moved less than recovery_progress_m for this long [s]"
    )
    recovery_progress_m: float = Field(0.3, gt=0.0, description="...the least movement that counts as progress [m]")
    recovery_backup_m: float = Field(0.5, ge=0.0, description="how far a recovery backs up along the driven path [m]")
    recovery_phase_s: float = Field(3.0, gt=0.0, description="longest back-up or turn of a recovery [s]")
    recovery_wait_s: float = Field(1.0, ge=0.0, description="how long a recovery waits before re-planning [s]")


class TrackerParams(_Section):
    """20 Hz tracker turning the MPC prediction into body-frame cmd_vel."""

    period_s: float = Field(0.05, gt=0.0, description="tracker period [s]")
    kp_xy: float = Field(1.0, ge=0.0, description="position correction gain [1/s]")
    kp_yaw: float = Field(1.0, ge=0.0, description="yaw correction gain [1/s]")
    stale_after_s: float = Field(0.5, gt=0.0, description="plan, pose or scan older than this: command zero [s]")
    max_offset_m: float = Field(
        0.5, gt=0.0, description="a plan whose state now is farther than this from the pose is not followed [m]"
    )
    path_margin_s: float = Field(
        0.5, gt=0.0, description="a path older than planner.period_s plus this is stale: no plan, zero command [s]"
    )


class RobotLimits(_Section):
    """Body-frame velocity box of the robot (the MPC bounds and the tracker clamp)."""

    vx_min: float = Field(-0.5, le=0.0, description="[m/s]")
    vx_max: float = Field(1.0, gt=0.0, description="[m/s]")
    vy_max: float = Field(0.5, ge=0.0, description="|vy| bound [m/s]")
    omega_max: float = Field(1.5, gt=0.0, description="|omega| bound [rad/s]")

    def clip(self, vx: float, vy: float, omega: float) -> tuple[float, float, float]:
        """Each axis clipped to the box, [m/s] and [rad/s]; a non-finite value is 0 (``max`` and
        ``min`` would pass a NaN through)."""

        def clip(value: float, low: float, high: float) -> float:
            return min(max(value, low), high) if math.isfinite(value) else 0.0

        return (
            clip(vx, self.vx_min, self.vx_max),
            clip(vy, -self.vy_max, self.vy_max),
            clip(omega, -self.omega_max, self.omega_max),
        )


class RobotParams(_Section):
    """The body's footprint: one rectangle for the sim's contact check, planner, MPC and monitor."""

    length_m: float = Field(0.70, gt=0.0, le=5.0, description="footprint along body x [m]")
    width_m: float = Field(0.31, gt=0.0, le=5.0, description="footprint along body y [m]")
    margin_m: float = Field(0.05, ge=0.0, le=1.0, description="clearance kept on top of the rectangle [m]")

    def footprint(self) -> Footprint:
        return Footprint(length_m=self.length_m, width_m=self.width_m, margin_m=self.margin_m)


class MonitorParams(_Section):
    """Collision monitor between the tracker and the robot: sweeps the footprint on the raw scan.

    The stop distance is the footprint's ``robot.margin_m``. The horizon must cover the longest
    stop, ``v / (2 decel) + latency`` at the fastest body point, or contacts beyond it go unseen.
    """

    horizon_s: float = Field(1.5, gt=0.0, le=10.0, description="T: how far ahead the command is swept [s]")
    decel_mps2: float = Field(1.0, gt=0.0, le=20.0, description="braking the robot can count on [m/s^2]")
    latency_s: float = Field(
        0.15, ge=0.0, le=2.0, description="command to braking delay: one tick plus the plant lag [s]"
    )
    min_points: int = Field(3, ge=1, le=1000, description="returns needed in the stop distance for a contact")
    blind_fraction: float = Field(
        0.25, gt=0.0, lt=1.0, description="a scan with fewer returns than this times the usual count is no scan"
    )


TimeReference = Literal["paper", "route"]


class ScoreParams(_Section):
    """How the offline tuner scores an episode (``services/tuner/score.py``); no service reads it.

    ``t_ref`` is the reference time of the time term tau = min(1, T_ref / T) of eq. 19:

    * ``paper``: the paper's T_ref = d0 / 0.5 m/s. The robot drives faster than 0.5 m/s wherever
      it can, so tau is 1 on every tuning task and the score cannot reward speed.
    * ``route``: the sim's ground-truth route length over ``limits.vx_max``, the T_opt of the
      clutter metric (the task's ``reference_route_m`` on generated worlds, else the route of
      ``services/sim/route.py``): only a robot driving that route at full speed all the way gets
      tau near 1, so tau measures how close the robot comes to it.
    """

    t_ref: TimeReference = Field(
        "paper", description="reference time of tau: paper (d0 / 0.5 m/s) or route (route length / vx_max)"
    )


class StackParams(_Section):
    """Everything a stack instance reads from its params file (``[score]``: only the tuner)."""

    mpc: MpcParams = MpcParams()
    grid: GridParams = GridParams()
    graph: GraphParams = GraphParams()
    planner: PlannerParams = PlannerParams()
    tracker: TrackerParams = TrackerParams()
    limits: RobotLimits = RobotLimits()
    robot: RobotParams = RobotParams()
    monitor: MonitorParams = MonitorParams()
    score: ScoreParams = ScoreParams()

    @model_validator(mode="before")
    @classmethod
    def _grid_from_the_footprint(cls, data: object) -> object:
        """The grid's hard core (``inflation_m``: inscribed radius plus margin), its bridging gap
        (``bridge_gap_m``: an opening narrower than the body's width plus margins cannot be passed)
        and its self filter (``self_radius_m``: the inscribed radius; a 0.3 m filter hid a post beside
        the body from the MPC) follow ``[robot]`` unless the file sets them."""
        if not isinstance(data, dict) or not isinstance(data.get("robot", {}), dict):
            return data
        grid = data.get("grid", {})
        if not isinstance(grid, dict):
            return data
        try:
            footprint = RobotParams.model_validate(data.get("robot", {})).footprint()
        except (ValidationError, ValueError):
            return data  # the robot section's own validation names the bad key
        derived = {
            "inflation_m": footprint.inscribed_radius_m + footprint.margin_m,
            "bridge_gap_m": footprint.width_m + 2 * footprint.margin_m,
            "self_radius_m": footprint.inscribed_radius_m,
        }
        return {**data, "grid": {**derived, **grid}}

    def with_theta(self, theta: dict[str, float]) -> StackParams:
        """A copy with the tunable MPC values replaced; ``ParamsError`` for unknown names or values
        outside their bounds."""
        unknown = set(theta) - set(TUNABLE_NAMES)
        if unknown:
            raise ParamsError(f"unknown tunable parameter(s): {', '.join(sorted(unknown))}")
        try:
            mpc = MpcParams.model_validate({**self.mpc.model_dump(), **theta})
        except ValidationError as error:
            raise ParamsError(f"theta: {_describe(error)}") from None
        return self.model_copy(update={"mpc": mpc})


def _describe(error: ValidationError) -> str:
    first = error.errors()[0]
    where = ".".join(str(part) for part in first["loc"]) or "<top level>"
    return f"{where}: {first['msg']}"


def parse_params(data: dict[str, object], source: str = "<params>") -> StackParams:
    """Validate a params mapping; ``ParamsError`` names the source and the offending key."""
    try:
        return StackParams.model_validate(data)
    except ValidationError as error:
        raise ParamsError(f"{source}: {_describe(error)}") from None


def load_params(path: str | Path | None) -> StackParams:
    """Read a TOML params file (``None``: the built-in defaults, which equal params/baseline.toml)."""
    if path is None:
        return StackParams()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ParamsError(f"{path}: no such params file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as error:
        raise ParamsError(f"{path}: cannot read params: {error}") from None
    return parse_params(data, str(path))


def dump_params(params: StackParams, path: str | Path, header: str = "") -> None:
    """Write a params file that ``load_params`` reads back to the same values."""
    text = tomli_w.dumps(params.model_dump())
    comment = "".join(f"# {line}\n" for line in header.splitlines())
    Path(path).write_text(comment + text)
