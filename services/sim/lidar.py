"""Simulated 3-D LiDAR: a fixed ray pattern cast by a ray engine (:mod:`services.sim.raycast`).

The default pattern resembles the Unitree L1 on the Go2 (360 x 90 degree dome, ~0.3 m above the
ground at the front of the body): 32 elevation rings from -30 to +60 degrees with 180 azimuth
samples each, 5,760 rays. With ``nonrepetitive`` the pattern is turned by a random fraction of
an azimuth step each scan, so successive scans fill the gaps as the L1's non-repetitive pattern
does. Returns get Gaussian range noise and random dropout; rays that hit nothing are dropped.
The ground (z = 0) is intersected analytically, not as a body.

Engines (``LidarConfig.engine``, side by side in ``navstack bench sim``): ``embree`` (the default)
casts against the merged static mesh in an Embree BVH and the dynamic obstacles analytically,
with pybullet's own hit formula, so its returns equal pybullet's (see
:mod:`services.sim.raycast`); ``pybullet`` casts with ``rayTestBatch`` in a client of its own
holding only the merged mesh of the static solids (:func:`add_merged_mesh`: rays against one
concave mesh are much cheaper than against many primitive bodies, and a
``collisionFilterMask`` roughly doubles the cost of a batch) and the few dynamic bodies.
Batches are capped at 16,383 rays because a batch of exactly 16,384 silently loses results.
"""

from __future__ import annotations

import math
from typing import Literal

import numba
import numpy as np
import pybullet as p
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from services.sim.raycast import MAX_BATCH, PybulletRays, RayEngine, mesh_chunks
from shared.worlds import Box, Cylinder, Solid

__all__ = ["MAX_BATCH", "Lidar", "LidarConfig", "add_merged_mesh", "primitive_body", "ray_directions"]


class LidarConfig(BaseModel):
    """Ray pattern, range model and mounting of the simulated LiDAR."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    channels: int = Field(32, ge=1, le=256, description="elevation rings")
    elevation_min_deg: float = Field(-30.0, ge=-90.0, le=90.0, description="lowest ring [deg]")
    elevation_max_deg: float = Field(60.0, ge=-90.0, le=90.0, description="highest ring [deg]")
    azimuth_samples: int = Field(180, ge=1, le=4096, description="rays per ring")
    azimuth_fov_deg: float = Field(360.0, gt=0.0, le=360.0, description="horizontal field of view [deg]")
    range_min_m: float = Field(0.05, ge=0.0, description="returns closer than this are dropped [m]")
    range_max_m: float = Field(30.0, gt=0.0, description="maximum range [m]")
    noise_std_m: float = Field(0.01, ge=0.0, description="Gaussian range noise sigma [m]")
    dropout: float = Field(0.0, ge=0.0, lt=1.0, description="probability that a return is lost")
    mount_xyz: tuple[float, float, float] = Field(
        (0.28, 0.0, 0.30), description="sensor origin in the body frame, z above the ground [m]"
    )
    mount_pitch_deg: float = Field(0.0, ge=-90.0, le=90.0, description="positive tilts the sensor down [deg]")
    nonrepetitive: bool = Field(True, description="turn the pattern by a random sub-step azimuth each scan")
    ground: bool = Field(True, description="report returns from the ground plane z = 0")
    num_threads: int = Field(0, ge=0, description="rayTestBatch threads (0: all cores; engine pybullet)")
    engine: Literal["embree", "pybullet"] = Field(
        "embree", description="ray engine: an Embree BVH (returns equal to pybullet's) or pybullet rayTestBatch"
    )

    @model_validator(mode="after")
    def _check(self) -> LidarConfig:
        if self.elevation_max_deg < self.elevation_min_deg:
            raise ValueError("elevation_max_deg must be >= elevation_min_deg")
        if self.range_min_m >= self.range_max_m:
            raise ValueError("range_min_m must be below range_max_m")
        return self

    @property
    def n_rays(self) -> int:
        return self.channels * self.azimuth_samples

    @property
    def azimuth_step_rad(self) -> float:
        full = self.azimuth_fov_deg >= 360.0
        n = self.azimuth_samples if full else max(self.azimuth_samples - 1, 1)
        return math.radians(self.azimuth_fov_deg) / n


def ray_directions(config: LidarConfig) -> np.ndarray:
    """(N, 3) unit ray directions in the sensor frame (x forward, z up), ring by ring."""
    if config.channels == 1:
        elevations = np.array([math.radians(config.elevation_min_deg)])
    else:
        elevations = np.radians(np.linspace(config.elevation_min_deg, config.elevation_max_deg, config.channels))
    half = math.radians(config.azimuth_fov_deg) / 2.0
    azimuths = -half + config.azimuth_step_rad * np.arange(config.azimuth_samples)
    el, az = np.meshgrid(elevations, azimuths, indexing="ij")
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=-1)
    return dirs.reshape(-1, 3)


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def primitive_body(client: int, solid: Solid) -> int:
    """A static pybullet body with the exact box or cylinder shape of ``solid``."""
    if isinstance(solid, Box):
        half = [v / 2.0 for v in solid.size]
        shape = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client)
    else:
        assert isinstance(solid, Cylinder)
        shape = p.createCollisionShape(
            p.GEOM_CYLINDER, radius=solid.radius, height=solid.height, physicsClientId=client
        )
    orientation = p.getQuaternionFromEuler([solid.roll, solid.pitch, solid.yaw])
    return int(
        p.createMultiBody(
            0, shape, basePosition=list(solid.center), baseOrientation=orientation, physicsClientId=client
        )
    )


def add_merged_mesh(client: int, solids: tuple[Solid, ...] | list[Solid]) -> int:
    """Add all ``solids`` as concave triangle-mesh bodies (as few as the vertex limit allows,
    :func:`services.sim.raycast.mesh_chunks`).

    Cylinders are tessellated (rays against cylinder primitives cost about 2.5 times rays
    against boxes). Returns the number of triangles.
    """
    triangles = 0
    for vertices, indices in mesh_chunks(solids):
        shape = p.createCollisionShape(
            p.GEOM_MESH,
            vertices=vertices.tolist(),
            indices=indices.ravel().tolist(),
            flags=p.GEOM_FORCE_CONCAVE_TRIMESH,
            physicsClientId=client,
        )
        p.createMultiBody(0, shape, physicsClientId=client)
        triangles += len(indices)
    return triangles


class Lidar:
    """Casts the pattern of ``config`` with a ray engine (``PybulletRays``, ``EmbreeRays``)."""

    def __init__(self, config: LidarConfig, engine: RayEngine, rng: np.random.Generator) -> None:
        self.config = config
        self.engine = engine
        self.rng = rng
        self.directions = ray_directions(config)

    def sensor_pose(self, x: float, y: float, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """World origin (3,) and rotation (3, 3) of the sensor for a robot at (x, y, yaw)."""
        R_body = _rot_z(yaw)
        origin = np.array([x, y, 0.0]) + R_body @ np.asarray(self.config.mount_xyz)
        return origin, R_body @ _rot_y(math.radians(self.config.mount_pitch_deg))

    def ranges(
        self, origin: np.ndarray, rotation: np.ndarray, num_threads: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free range per ray [m] (inf for a miss) and the world directions (N, 3)."""
        cfg = self.config
        if cfg.nonrepetitive:
            rotation = rotation @ _rot_z(self.rng.uniform(0.0, cfg.azimuth_step_rad))
        dirs = self.directions @ rotation.T
        if isinstance(self.engine, PybulletRays):
            threads = cfg.num_threads if num_threads is None else num_threads
            fractions = self.engine.fractions(origin, dirs, cfg.range_max_m, threads)
        else:
            fractions = self.engine.fractions(origin, dirs, cfg.range_max_m)
        ranges = fractions * cfg.range_max_m
        if cfg.ground and origin[2] > 0.0:
            down = dirs[:, 2] < 0.0
            t_ground = np.full(len(dirs), math.inf)
            t_ground[down] = -origin[2] / dirs[down, 2]
            ranges = np.minimum(ranges, t_ground)
        return ranges, dirs

    def scan(self, x: float, y: float, yaw: float, num_threads: int | None = None) -> np.ndarray:
        """World-frame returns (M, 3) float32 of one scan from a robot at (x, y, yaw)."""
        cfg = self.config
        origin, rotation = self.sensor_pose(x, y, yaw)
        ranges, dirs = self.ranges(origin, rotation, num_threads)
        # draw noise and dropout for every ray so the random stream does not depend on the hits
        noisy = ranges + self.rng.normal(0.0, cfg.noise_std_m, len(ranges)) if cfg.noise_std_m > 0 else ranges
        kept = self.rng.random(len(ranges)) >= cfg.dropout if cfg.dropout > 0 else np.ones(len(ranges), bool)
        valid = kept & (ranges <= cfg.range_max_m) & (noisy >= cfg.range_min_m)
        return _returns(origin, dirs, noisy, valid)


@numba.njit("float32[:, ::1](float64[::1], float64[:, ::1], float64[::1], bool_[::1])", cache=True, nogil=True)
def _returns(
    origin: NDArray[np.float64], dirs: NDArray[np.float64], ranges: NDArray[np.float64], valid: NDArray[np.bool_]
) -> NDArray[np.float32]:
    """The points ``origin + dirs * ranges`` (in float64, then float32) of the ``valid`` rays, in order:
    compiled, because numpy's masked copies cost more than the arithmetic on a 5,760-ray scan."""
    points = np.empty((np.count_nonzero(valid), 3), dtype=np.float32)
    k = 0
    for i in range(valid.shape[0]):
        if valid[i]:
            for c in range(3):
                points[k, c] = np.float32(origin[c] + dirs[i, c] * ranges[i])
            k += 1
    return points
