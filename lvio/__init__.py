"""lvio: ROS-free LiDAR-visual-inertial odometry for underground mobile robots.

One import namespace: the repository's top-level folders install as
``lvio.frontends``, ``lvio.backend``, ``lvio.enhance``, ``lvio.datasets`` and ``lvio.tools``.
"""

__version__ = "0.1.0"
