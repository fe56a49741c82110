"""Back end: the gtsam fixed-lag smoother over keyframes."""
