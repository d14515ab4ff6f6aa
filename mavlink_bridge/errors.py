"""One exception tree for the bridge. pymavlink and socket errors are translated here,
at the boundary, with `raise … from`; callers catch `BridgeError` or a subclass."""

from __future__ import annotations

from pymavlink.dialects.v20 import common as mavlink2


def _enum_name(enum: str, value: int | None) -> str:
    if value is None:
        return "none"
    entry = mavlink2.enums.get(enum, {}).get(value)
    return entry.name if entry is not None else str(value)


class BridgeError(Exception):
    """Base of every error the bridge raises."""


class LinkError(BridgeError):
    """The link cannot be opened, or was closed."""


class VehicleNotFoundError(BridgeError):
    """No heartbeat from that system within the time allowed."""

    def __init__(self, system_id: int, timeout_s: float) -> None:
        super().__init__(f"no heartbeat from system {system_id} within {timeout_s:g} s")
        self.system_id = system_id
        self.timeout_s = timeout_s


class VehicleConflictError(BridgeError):
    """The vehicle's system id is claimed by a second source (two autopilots with one id on a
    link): nothing is sent to it until the conflict is cleared (`Vehicle.clear_conflict`)."""

    def __init__(self, system_id: int, reason: str) -> None:
        super().__init__(f"vehicle {system_id}: nothing sent, its system id is in conflict: {reason}")
        self.system_id = system_id
        self.reason = reason


class CommandError(BridgeError):
    """A command the vehicle answered with something other than ACCEPTED."""

    def __init__(self, command: int, result: int) -> None:
        name, outcome = _enum_name("MAV_CMD", command), _enum_name("MAV_RESULT", result)
        super().__init__(f"{name} ({command}) failed: {outcome} ({result})")
        self.command = command
        self.result = result


class CommandDenied(CommandError):  # noqa: N818 - the MAVLink result's own name
    """MAV_RESULT_DENIED: a precondition failed (battery, no GPS, not landed…)."""


class CommandTemporarilyRejected(CommandError):  # noqa: N818
    """MAV_RESULT_TEMPORARILY_REJECTED: try again later."""


class CommandUnsupported(CommandError):  # noqa: N818
    """MAV_RESULT_UNSUPPORTED: the vehicle does not know the command."""


class CommandFailed(CommandError):  # noqa: N818
    """MAV_RESULT_FAILED (or any other non-accepted result)."""


class CommandTimeout(BridgeError):  # noqa: N818
    """No COMMAND_ACK after every attempt."""

    def __init__(self, command: int, attempts: int, timeout_s: float) -> None:
        super().__init__(
            f"{_enum_name('MAV_CMD', command)} ({command}): no COMMAND_ACK after {attempts} attempts "
            f"of {timeout_s:g} s"
        )
        self.command = command
        self.attempts = attempts


class MissionTransferError(BridgeError):
    """A mission upload, download or clear that failed; `code` is the MAV_MISSION_RESULT
    (None when the vehicle stopped answering)."""

    def __init__(self, operation: str, code: int | None, mission_type: int = 0, detail: str = "") -> None:
        reason = _enum_name("MAV_MISSION_RESULT", code) if code is not None else "timeout"
        text = f"mission {operation} failed: {reason}"
        if detail:
            text += f" ({detail})"
        super().__init__(text)
        self.operation = operation
        self.code = code
        self.mission_type = mission_type


class MissionTimeout(MissionTransferError):  # noqa: N818
    """The vehicle stopped answering during a mission transfer."""

    def __init__(self, operation: str, mission_type: int = 0, detail: str = "") -> None:
        super().__init__(operation, None, mission_type, detail)


def command_error(command: int, result: int) -> CommandError:
    """The typed error for a COMMAND_ACK result."""
    cls = {
        mavlink2.MAV_RESULT_DENIED: CommandDenied,
        mavlink2.MAV_RESULT_TEMPORARILY_REJECTED: CommandTemporarilyRejected,
        mavlink2.MAV_RESULT_UNSUPPORTED: CommandUnsupported,
    }.get(result, CommandFailed)
    return cls(command, result)
