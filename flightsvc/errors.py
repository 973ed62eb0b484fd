"""Typed errors of the offboard service.

Every error a user can cause (a bad URL, an unknown profile, a port in use, no vehicle answering, a command
the vehicle refuses) is a :class:`FlightServiceError` with a one-line message; the CLI prints it and exits
non-zero.  Refusals by the vehicle carry the ``MAV_RESULT`` it answered.
"""

from __future__ import annotations

from firmware_profiles.mavlink_wire import dialect as mavlink


def mav_result_name(result: int | None) -> str:
    if result is None:
        return "NO_ANSWER"
    entry = mavlink.enums["MAV_RESULT"].get(int(result))
    return entry.name.removeprefix("MAV_RESULT_") if entry is not None else f"MAV_RESULT({result})"


def mav_cmd_name(command: int) -> str:
    entry = mavlink.enums["MAV_CMD"].get(int(command))
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"MAV_CMD({command})"


class FlightServiceError(Exception):
    """Base class: a failure the service reports in one clear line."""


class ConfigError(FlightServiceError, ValueError):
    """Bad user input: an unknown profile, controller, trajectory, estimator or option."""


class LinkUrlError(ConfigError):
    """A connection URL that cannot be parsed."""


class LinkError(FlightServiceError, OSError):
    """The link cannot be opened or used (port in use, no such serial device, ...)."""


class ConnectionTimeout(FlightServiceError, TimeoutError):
    """No vehicle answered (no heartbeat) within the timeout."""


class SigningError(FlightServiceError):
    """MAVLink 2 signing: the vehicle does not sign, or signs with another key (nothing it sends is
    accepted), or the key itself cannot be used."""


class HeartbeatLost(FlightServiceError):
    """The vehicle's heartbeat stopped for longer than the heartbeat timeout."""


class CommandTimeout(FlightServiceError, TimeoutError):
    """A command got no (final) COMMAND_ACK within its retries."""

    def __init__(self, command: int, attempts: int, timeout_s: float, what: str = "") -> None:
        self.command = int(command)
        self.attempts = attempts
        self.result: int | None = None
        super().__init__(what or f"{mav_cmd_name(command)}: no answer from the vehicle after {attempts} "
                                 f"attempt(s) ({timeout_s:.1f} s)")


class CommandDenied(FlightServiceError):
    """The vehicle answered a command with a MAV_RESULT other than ACCEPTED."""

    def __init__(self, command: int, result: int, what: str = "") -> None:
        self.command = int(command)
        self.result = int(result)
        super().__init__(what or f"{mav_cmd_name(command)} refused by the vehicle: {mav_result_name(result)}")


class ParamError(FlightServiceError):
    """A parameter that does not exist, or that the vehicle did not read back as set."""


class UnsupportedCommandKind(FlightServiceError):
    """The controller's command kind cannot be sent to this vehicle (e.g. direct motor commands to PX4)."""


class FlightError(FlightServiceError):
    """A flight phase (takeoff, landing) did not reach its goal in time."""


class FlightLogError(Exception):
    """Base of the errors a user can get from reading / analysing a log (one clear line each)."""


class LogFormatError(FlightLogError):
    """The file is not a readable MCAP / ULog flight log."""


class MissingDataError(FlightLogError):
    """The log lacks what an analysis needs (no reference, no position, empty segment, ...)."""
