"""A real robot's drive from ROS 1 / ROS 2 bags, resampled into the store's episode format (docs/data.md):
``reading`` (bag messages -> time series), ``transforms`` (the odometry frame's pose in the world from the bag's
/tf_static and /tf), ``resampling`` (to the store's step, gaps, steering from a Twist), ``writing`` (an elevation
grid -> a World, the pieces -> episodes, what a stored episode shares with its re-import), on the settings
of ``config``."""

from .config import RosbagImportConfig
from .reading import bag_name, bag_paths, read_bag, typestore
from .resampling import MAX_BAG_STEPS, MIN_STEER_SPEED_MPS
from .writing import CLIPPED_WARN_SHARE, RESUME_ATTRS, episodes_of

__all__ = ["RosbagImportConfig", "bag_name", "bag_paths", "read_bag", "typestore", "MAX_BAG_STEPS",
           "MIN_STEER_SPEED_MPS", "CLIPPED_WARN_SHARE", "episodes_of", "RESUME_ATTRS"]
