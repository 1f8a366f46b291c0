"""Vehicles an agent can fly: ``sim``, the built-in one (:mod:`services.vehicles.builtin`), or
``mavsdk`` (:class:`services.vehicles.px4.MavsdkVehicle`: PX4, or ``swarmshare vehicle-sim``
(:mod:`services.vehicles.emulator`), through MAVSDK). The agent's safety filter is
:mod:`services.vehicles.safety`.
"""

from __future__ import annotations

from swarmshare.services.config import Config
from swarmshare.services.extras import needed
from swarmshare.services.vehicles.builtin import FloatArray, Vehicle, sim_vehicle


def make_vehicle(cfg: Config, index: int, initial_state: FloatArray) -> Vehicle:
    """The vehicle agent ``index`` flies, as ``cfg.vehicle.kind`` says.

    Parameters
    ----------
    cfg:
        The configuration (``[vehicle]`` and the control limits).
    index:
        The agent's index.
    initial_state:
        (px, py, vx, vy) at the start: the built-in vehicle starts there; a MAVSDK vehicle
        must be found there.
    """
    if cfg.vehicle.kind == "mavsdk":
        with needed("px4", 'vehicle.kind = "mavsdk"'):  # MAVSDK, loaded only when flown
            from swarmshare.services.vehicles.px4 import MavsdkVehicle

        return MavsdkVehicle(cfg.vehicle, index, initial_state, control=cfg.control)
    return sim_vehicle(cfg, index, initial_state)
