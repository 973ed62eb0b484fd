"""simplant physics: pure, steppable 6-DoF multirotor (numba kernels + Python wrapper), disturbances,
sensors.  No I/O, no wall clock."""

from .disturbances import Disturbance, DisturbanceError, Uncertainty, make_disturbance
from .plant import PlantSim
from .rigid_body import N_BASE, STATE, advance, ground_contact, pack_params, rk4_step, specific_force_frd
from .sensors import Sensor, SensorSuite, make_sensor

__all__ = [
    "N_BASE",
    "STATE",
    "Disturbance",
    "DisturbanceError",
    "PlantSim",
    "Sensor",
    "SensorSuite",
    "Uncertainty",
    "advance",
    "ground_contact",
    "make_disturbance",
    "make_sensor",
    "pack_params",
    "rk4_step",
    "specific_force_frd",
]
