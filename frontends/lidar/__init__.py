"""LiDAR front end: deskew, range image, segmentation, features, local map, matching, degeneracy.

Public API::

    from lvio.frontends.lidar import LidarConfig, LidarFrontend, LidarResult, LidarHealth, Correspondences
    from lvio.frontends.lidar.odometry import LidarOnlyOdometry
"""

from lvio.frontends.lidar.config import LidarConfig
from lvio.frontends.lidar.frontend import LidarFrontend, LidarHealth, LidarResult
from lvio.frontends.lidar.matching import Correspondences

__all__ = ["Correspondences", "LidarConfig", "LidarFrontend", "LidarHealth", "LidarResult"]
