"""The shell side of ``shared.moving``: a service's ``ScanTracker`` fed a cloud, counted in health.

The MPC and the monitor each keep a tracker of their own (the monitor must not depend on the
MPC); both count ``mover_scans`` (scans with any moving cluster) and ``movers_seen`` (moving
clusters summed over scans) the same way, here.
"""

from __future__ import annotations

from shared.moving import ScanTracker, TrackedScan
from shared.params import StackParams
from shared.runtime.service import ServiceShell
from shared.schemas import PointCloud, Pose2D


def track_scan(
    shell: ServiceShell, scans: ScanTracker, cloud: PointCloud, pose: Pose2D, params: StackParams
) -> TrackedScan:
    """``cloud`` through ``scans`` (once: a cloud seen before is not tracked again), seen from
    ``pose``; the tracker's latest scan."""
    where = (pose.x, pose.y, pose.psi)
    footprint = params.robot.footprint()
    if scans.see(cloud, cloud.points, where, cloud.header.stamp, params.grid, footprint) and (
        clusters := scans.latest.movers.clusters
    ):
        shell.count("mover_scans")
        shell.count("movers_seen", clusters)
    return scans.latest
