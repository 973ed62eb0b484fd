"""Hardware/software in the loop: simplant's plant as the simulator of real PX4 firmware through PX4's
simulator MAVLink API (``simplant hil``; docs/hil.md).

* :mod:`.bridge` (pure): :class:`HilBridge` -- sensors out (HIL_SENSOR, HIL_GPS, HIL_STATE_QUATERNION),
  HIL_ACTUATOR_CONTROLS in, the lockstep rule;
* :mod:`.sensors` (pure): IMU, magnetometer, barometer, GPS models;
* :mod:`.wire` (pure): the stream decoder (TCP / serial);
* :mod:`.params` (pure): the PX4 airframe and parameters of a profile (``--print-params``);
* :mod:`.io`: the TCP / serial transports and the lockstep / realtime loops.
"""

from .bridge import HilBridge, HilConfig, HilError, LockstepError

__all__ = ["HilBridge", "HilConfig", "HilError", "LockstepError"]
