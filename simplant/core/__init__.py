"""simplant's vehicle core: :class:`VehicleCore` (physics + PX4-like autopilot + sensors, pure), split by
concern into ``layouts``, ``arena``, ``kernels``, ``px4_params``, ``vehicle`` and its parts ``setpoint_input``,
``readouts``, ``arm_io`` (see ``vehicle``'s
docstring and docs/architecture.md "simplant autopilot + VehicleCore")."""

from simplant.autopilot.setpoints import SetpointError

from .layouts import TEL_N, TELEMETRY
from .vehicle import MAG_NED_GAUSS, VehicleCore

__all__ = ["MAG_NED_GAUSS", "TELEMETRY", "TEL_N", "SetpointError", "VehicleCore"]
