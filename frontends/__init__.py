"""Front ends: each proposes a relative pose with covariance and health (IMU, LiDAR, visual)."""
