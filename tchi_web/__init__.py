"""tchi-web: visualizer and teaching app for the three-cable haptic interface (TCHI).

The numeric core (layer 1) is re-exported here and needs only numpy::

    from tchi_web import Geometry, TensionLimits, forward_kinematics, check_force, map_force
"""

from tchi_web import core as _core
from tchi_web.core import *  # noqa: F403

__version__ = "0.1.0"
__all__ = ["__version__"]
__all__ += _core.__all__
