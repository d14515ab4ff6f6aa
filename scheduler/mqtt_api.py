"""The daemon's MQTT API: topics, payload models, parsing of what clients send.

Every payload is one UTF-8 JSON object of at most `MAX_PAYLOAD_BYTES`,
validated by a pydantic model (unknown fields are refused, types are strict:
`"47.1"` is not a number, `1.0` is not an integer, NaN and infinities are
refused). `parse_submit` and `parse_cancel` turn a raw payload into a model or
a `PayloadError` whose `reason` is one sentence for the client and whose
`task_id` says where the rejection can be published: on the task's status
topic when the id could be read, else on `tasks/rejected`.

`python -m scheduler.mqtt_api --write docs/mqtt-api.md` regenerates the API
document from these models; a test keeps the committed file in step.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Final, Literal, Self, TypeVar

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from pydantic_core import ErrorDetails

MAX_PAYLOAD_BYTES: Final = 16384
MAX_DEADLINE_UNIX: Final = 4_102_444_800.0  # 2100-01-01: later is a typo or an attack, not a plan
MAX_DEADLINE_IN_S: Final = 31_536_000.0  # a year of mission time
TOPIC_ROOT: Final = "uavsched"

ID_PATTERN: Final = r"^[A-Za-z0-9_.-]{1,64}$"
_ID_RE: Final = re.compile(ID_PATTERN)

Id = Annotated[str, Field(pattern=ID_PATTERN, description="1 to 64 of A-Z a-z 0-9 _ . -")]
Lat = Annotated[float, Field(ge=-90, le=90, description="WGS84 latitude, degrees")]
Lon = Annotated[float, Field(ge=-180, le=180, description="WGS84 longitude, degrees")]
UnixTime = Annotated[float, Field(ge=0, description="Unix time, seconds")]
MissionTime = Annotated[float, Field(ge=0, description="Seconds since the daemon's mission clock started")]
Reason = Annotated[str, Field(max_length=500)]

TaskState = Literal[
    "accepted", "rejected", "assigned", "in_progress", "completed", "failed", "expired", "cancelled"
]
TASK_STATES: Final[tuple[TaskState, ...]] = (
    "accepted",
    "rejected",
    "assigned",
    "in_progress",
    "completed",
    "failed",
    "expired",
    "cancelled",
)
LandedStateName = Literal["unknown", "on_ground", "in_air", "taking_off", "landing"]
Action = Literal["serve", "charge", "hold"]


def _check_segment(kind: str, value: str) -> str:
    if not _ID_RE.fullmatch(value):
        msg = f"{kind} {value!r} is not usable in a topic: it must match {ID_PATTERN}"
        raise ValueError(msg)
    return value


@dataclass(frozen=True)
class Topics:
    """The topics of one fleet, all under `uavsched/<fleet_id>/`."""

    fleet_id: str

    def __post_init__(self) -> None:
        _check_segment("fleet id", self.fleet_id)

    @property
    def prefix(self) -> str:
        return f"{TOPIC_ROOT}/{self.fleet_id}"

    @property
    def submit(self) -> str:
        return f"{self.prefix}/tasks/submit"

    @property
    def cancel(self) -> str:
        return f"{self.prefix}/tasks/cancel"

    @property
    def rejected(self) -> str:
        return f"{self.prefix}/tasks/rejected"

    @property
    def events(self) -> str:
        return f"{self.prefix}/events"

    def status(self, task_id: str) -> str:
        return f"{self.prefix}/tasks/{_check_segment('task id', task_id)}/status"

    @property
    def status_filter(self) -> str:
        """Subscription filter for the status of every task."""
        return f"{self.prefix}/tasks/+/status"

    def vehicle_state(self, vehicle_id: str) -> str:
        return f"{self.prefix}/vehicles/{_check_segment('vehicle id', vehicle_id)}/state"

    @property
    def vehicle_state_filter(self) -> str:
        """Subscription filter for the state of every vehicle."""
        return f"{self.prefix}/vehicles/+/state"

    def task_id_from_status_topic(self, topic: str) -> str | None:
        """The task id in `<prefix>/tasks/<id>/status`, or None for any other topic."""
        return self._middle(topic, f"{self.prefix}/tasks/", "/status")

    def vehicle_id_from_state_topic(self, topic: str) -> str | None:
        """The vehicle id in `<prefix>/vehicles/<id>/state`, or None for any other topic."""
        return self._middle(topic, f"{self.prefix}/vehicles/", "/state")

    @staticmethod
    def _middle(topic: str, head: str, tail: str) -> str | None:
        if not (topic.startswith(head) and topic.endswith(tail)):
            return None
        middle = topic[len(head) : len(topic) - len(tail)]
        return middle if _ID_RE.fullmatch(middle) else None


class _Payload(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True, allow_inf_nan=False)


class TaskSubmit(_Payload):
    """A task for the fleet: fly to a point, stay `service_s` seconds, by a deadline.

    Sent by clients on `tasks/submit`. Give exactly one of `deadline` (absolute,
    unix seconds) and `deadline_in_s` (relative: seconds of mission time after
    the daemon receives the task). Submitting again with the same `id` is safe:
    the daemon answers with the task's current status instead of adding it twice.
    """

    id: Id
    lat: Lat
    lon: Lon
    alt: Annotated[float, Field(ge=1, le=500, description="Metres above the home position")] = 30.0
    deadline: Annotated[
        float | None, Field(gt=0, le=MAX_DEADLINE_UNIX, description="Unix time, seconds (before 2100)")
    ] = None
    deadline_in_s: Annotated[
        float | None,
        Field(gt=0, le=MAX_DEADLINE_IN_S, description="Mission seconds after the daemon receives the task"),
    ] = None
    service_s: Annotated[float, Field(ge=0, le=3600, description="Seconds spent at the point")] = 0.0
    priority: Annotated[int, Field(ge=1, le=5, description="1 (lowest) to 5 (highest)")] = 1

    @model_validator(mode="after")
    def _one_deadline(self) -> Self:
        if (self.deadline is None) == (self.deadline_in_s is None):
            msg = "give exactly one of deadline and deadline_in_s"
            raise ValueError(msg)
        return self


class TaskCancel(_Payload):
    """Withdraw a task, sent by clients on `tasks/cancel`.

    A task that is still queued or assigned is cancelled; one already flying is
    cancelled and its vehicle replanned. The answer comes on the task's status topic.
    """

    id: Id


class TaskStatusMsg(_Payload):
    """Where a task stands, published by the daemon on `tasks/<id>/status` at every change.

    `accepted` or `rejected` answers a submit; `reason` says why a task was
    rejected, failed or expired. `mission_s` is null before the mission clock starts.
    """

    id: Id
    state: TaskState
    vehicle: Id | None = None
    reason: Reason | None = None
    at: UnixTime
    mission_s: MissionTime | None = None


class TaskRejectedMsg(_Payload):
    """A payload refused before its task id could be read, published by the daemon on `tasks/rejected`.

    `source_topic` is the topic the payload came in on; `reason` names the problem.
    """

    source_topic: Annotated[str, Field(max_length=256)]
    reason: Reason
    at: UnixTime
    mission_s: MissionTime | None = None


class VehicleStateMsg(_Payload):
    """One vehicle as the daemon sees it, published retained on `vehicles/<id>/state`.

    `in_service` is false when the daemon has taken the vehicle out of the
    schedule (link lost, failsafe, fault); `reason` then says why.
    """

    id: Id
    system_id: Annotated[int, Field(ge=1, le=255, description="MAVLink system id")]
    lat: Lat
    lon: Lon
    rel_alt_m: Annotated[float, Field(description="Metres above the home position")]
    soc_pct: Annotated[
        float,
        Field(
            ge=0,
            le=100,
            description=(
                "Battery state of charge, percent: the daemon's estimate now (the last report less "
                "what the vehicle drew since)"
            ),
        ),
    ]
    battery_age_s: Annotated[
        float | None,
        Field(ge=0, description="Mission seconds since the last battery report; null if none yet"),
    ] = None
    mode: Annotated[str, Field(max_length=64, description="PX4 mode name, e.g. AUTO.MISSION")]
    armed: bool
    landed_state: LandedStateName
    task: Id | None = None
    link_up: bool
    in_service: bool
    reason: Reason | None = None
    at: UnixTime


class DecisionMsg(_Payload):
    """One scheduling decision, published by the daemon on `events`.

    `reason` is `policy` for the policy's choice, or `safety: …` when a safety
    rule overrode it (e.g. `safety: battery critical`).
    """

    at: UnixTime
    mission_s: MissionTime
    vehicle: Id
    action: Action
    task: Id | None = None
    station: Id | None = None
    reason: Reason | None = None


PAYLOAD_MODELS: Final[tuple[type[_Payload], ...]] = (
    TaskSubmit,
    TaskCancel,
    TaskStatusMsg,
    TaskRejectedMsg,
    VehicleStateMsg,
    DecisionMsg,
)


class PayloadError(ValueError):
    """A payload that is not a valid message: `reason` for the client, `task_id` if it could be read."""

    def __init__(self, reason: str, task_id: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.task_id = task_id


_M = TypeVar("_M", bound=_Payload)
_MAX_REASONS: Final = 3


def _reject_constant(name: str) -> Any:
    msg = f"{name} is not allowed"
    raise ValueError(msg)


def _describe(error: ErrorDetails) -> str:
    where = ".".join(str(part) for part in error["loc"])
    if error["type"] == "missing":
        return f"missing field {where!r}"
    if error["type"] == "extra_forbidden":
        return f"unknown field {where!r}"
    message = error["msg"]
    if error["type"] == "value_error":
        ctx = error.get("ctx") or {}
        message = str(ctx.get("error", message))
    return f"{where}: {message}" if where else message


def _parse(model: type[_M], payload: bytes) -> _M:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise PayloadError(f"payload is {len(payload)} bytes; the limit is {MAX_PAYLOAD_BYTES}")
    try:
        data = json.loads(payload, parse_constant=_reject_constant)
    except UnicodeDecodeError:
        raise PayloadError("not valid JSON: the payload is not UTF-8 text") from None
    except RecursionError:  # a few KiB of "[[[[…" is enough to exhaust the parser's stack
        raise PayloadError("not valid JSON: nested too deeply") from None
    except ValueError as exc:  # json.JSONDecodeError and the NaN refusal
        raise PayloadError(f"not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise PayloadError(f"the payload must be a JSON object, not {type(data).__name__}")
    raw_id = data.get("id")
    task_id = raw_id if isinstance(raw_id, str) and _ID_RE.fullmatch(raw_id) else None
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False)
        reason = "; ".join(_describe(e) for e in errors[:_MAX_REASONS])
        if len(errors) > _MAX_REASONS:
            reason += f" (and {len(errors) - _MAX_REASONS} more)"
        raise PayloadError(reason, task_id) from None


def parse_submit(payload: bytes) -> TaskSubmit:
    """A `TaskSubmit` from a raw payload, or `PayloadError`."""
    return _parse(TaskSubmit, payload)


def parse_cancel(payload: bytes) -> TaskCancel:
    """A `TaskCancel` from a raw payload, or `PayloadError`."""
    return _parse(TaskCancel, payload)


def json_schemas() -> dict[str, dict[str, Any]]:
    """The JSON Schema of every payload model, by model name."""
    return {model.__name__: model.model_json_schema() for model in PAYLOAD_MODELS}


# --- the generated document -------------------------------------------------------------------

_EXAMPLE_AT: Final = 1_767_225_600.0  # 2026-01-01T00:00:00Z

EXAMPLES: Final[Mapping[type[_Payload], _Payload]] = {
    TaskSubmit: TaskSubmit(
        id="survey-17", lat=47.3977, lon=8.5456, alt=40.0, deadline_in_s=900.0, service_s=30.0, priority=3
    ),
    TaskCancel: TaskCancel(id="survey-17"),
    TaskStatusMsg: TaskStatusMsg(
        id="survey-17", state="assigned", vehicle="uav-2", at=_EXAMPLE_AT + 1.5, mission_s=421.5
    ),
    TaskRejectedMsg: TaskRejectedMsg(
        source_topic="uavsched/demo/tasks/submit",
        reason="not valid JSON: Expecting value: line 1 column 1 (char 0)",
        at=_EXAMPLE_AT,
        mission_s=420.0,
    ),
    VehicleStateMsg: VehicleStateMsg(
        id="uav-2",
        system_id=2,
        lat=47.3981,
        lon=8.5462,
        rel_alt_m=39.6,
        soc_pct=71.5,
        mode="AUTO.MISSION",
        armed=True,
        landed_state="in_air",
        task="survey-17",
        link_up=True,
        in_service=True,
        at=_EXAMPLE_AT + 2.0,
    ),
    DecisionMsg: DecisionMsg(
        at=_EXAMPLE_AT + 1.5,
        mission_s=421.5,
        vehicle="uav-2",
        action="serve",
        task="survey-17",
        reason="policy",
    ),
}

# (topic under uavsched/<fleet_id>/, payload model, direction, note)
_TOPIC_ROWS: Final[tuple[tuple[str, type[_Payload], str, str], ...]] = (
    ("tasks/submit", TaskSubmit, "client → daemon", "submit a task"),
    ("tasks/cancel", TaskCancel, "client → daemon", "cancel a task"),
    ("tasks/<id>/status", TaskStatusMsg, "daemon → clients", "every change of a task's state"),
    ("tasks/rejected", TaskRejectedMsg, "daemon → clients", "payloads refused before their id was read"),
    ("vehicles/<id>/state", VehicleStateMsg, "daemon → clients", "**retained**; on change and every few s"),
    ("events", DecisionMsg, "daemon → clients", "every scheduling decision"),
)


def _doc_of(model: type[BaseModel]) -> str:
    return " ".join((model.__doc__ or "").split())


def _type_of(prop: Mapping[str, Any]) -> str:
    if "anyOf" in prop:
        return " or ".join(_type_of(p) for p in prop["anyOf"])
    if "enum" in prop:
        return " \\| ".join(f"`{v}`" for v in prop["enum"])
    if "const" in prop:
        return f"`{prop['const']}`"
    return str(prop.get("type", "any"))


def _limits_of(prop: Mapping[str, Any]) -> str:
    parts: list[str] = []
    for p in prop.get("anyOf", [prop]):
        for key, label in (
            ("minimum", "≥"),
            ("exclusiveMinimum", ">"),
            ("maximum", "≤"),
            ("exclusiveMaximum", "<"),
            ("maxLength", "length ≤"),
        ):
            if key in p:
                parts.append(f"{label} {p[key]}")
        if "pattern" in p:
            parts.append(f"pattern `{p['pattern']}`")
    return ", ".join(parts)


def _field_table(schema: Mapping[str, Any]) -> list[str]:
    required = set(schema.get("required", []))
    rows = ["| field | type | required | default | limits | description |", "|---|---|---|---|---|---|"]
    for name, prop in schema["properties"].items():
        default = "" if name in required else f"`{json.dumps(prop.get('default'))}`"
        rows.append(
            f"| `{name}` | {_type_of(prop)} | {'yes' if name in required else 'no'} | {default} "
            f"| {_limits_of(prop)} | {prop.get('description', '')} |"
        )
    return rows


def render_docs() -> str:
    """The Markdown text of docs/mqtt-api.md, generated from the models."""
    lines = [
        "# MQTT API",
        "",
        "<!-- Generated by `python -m scheduler.mqtt_api --write docs/mqtt-api.md` from",
        "     scheduler/mqtt_api.py; do not edit by hand (a test compares the two). -->",
        "",
        "The daemon talks to clients over MQTT 3.1.1. Every topic is under `uavsched/<fleet_id>/`;",
        "every payload is one UTF-8 JSON object of at most "
        f"{MAX_PAYLOAD_BYTES} bytes, published with QoS 1.",
        "Types are strict: numbers are JSON numbers (an integer is fine where a number is expected,",
        "not the other way round), strings are strings, unknown fields are refused, NaN and",
        "infinities are refused. Ids (task, vehicle, station, fleet) match "
        f"`{ID_PATTERN}`, so they are safe inside topics.",
        "",
        "## Topics",
        "",
        "| topic | payload | direction | notes |",
        "|---|---|---|---|",
    ]
    for topic, model, direction, note in _TOPIC_ROWS:
        lines.append(
            f"| `{topic}` | [`{model.__name__}`](#{model.__name__.lower()}) | {direction} | {note} |"
        )
    lines += [
        "",
        "Who may publish and read which topic is the broker's to enforce, with one user per",
        "program: the daemon alone publishes the daemon → clients topics, a fleet's submitters",
        "publish only its `tasks/submit` and `tasks/cancel` and read the answers, observers only",
        'read. docs/operations.md ("MQTT authorisation") explains the model; `examples/mosquitto/`',
        "has the mosquitto config and ACL.",
        "",
        "## Submitting a task",
        "",
        "1. Subscribe to `tasks/<id>/status` (QoS 1), then publish a `TaskSubmit` on `tasks/submit`.",
        "2. The daemon answers on `tasks/<id>/status` with `accepted`, or `rejected` and a `reason`.",
        "   A payload whose `id` cannot be read (not JSON, not an object, no valid `id`) is answered",
        "   with a `TaskRejectedMsg` on `tasks/rejected` instead.",
        "3. Without an answer, publish the same submit again (`uavsched submit` resends every 2 s);",
        "   a resubmit of a known id is answered with the task's current status.",
        "4. Later changes (`assigned`, `in_progress`, `completed`, `failed`, `expired`, `cancelled`)",
        "   follow on the same topic.",
        "",
        "Rejection reasons are one sentence naming the problem, for example:",
        "",
        f"- `payload is 20000 bytes; the limit is {MAX_PAYLOAD_BYTES}`",
        "- `not valid JSON: Expecting value: line 1 column 1 (char 0)`",
        "- `missing field 'lat'`",
        "- `lat: Input should be less than or equal to 90`",
        "- `unknown field 'colour'`",
        "- `give exactly one of deadline and deadline_in_s`",
        "- `overloaded: the fleet has 5000 open tasks, its limit; submit again later`",
        "- `the task store cannot take new work now (database or disk is full)`",
        "",
        "## Payloads",
        "",
    ]
    schemas = json_schemas()
    for model in PAYLOAD_MODELS:
        schema = schemas[model.__name__]
        example = EXAMPLES[model].model_dump(mode="json")
        lines += [
            f"### {model.__name__}",
            "",
            _doc_of(model),
            "",
            *_field_table(schema),
            "",
            "Example:",
            "",
            "```json",
            json.dumps(example, indent=2),
            "```",
            "",
            "<details><summary>JSON Schema</summary>",
            "",
            "```json",
            json.dumps(schema, indent=2, ensure_ascii=False),
            "```",
            "",
            "</details>",
            "",
        ]
    return "\n".join(lines).rstrip("\n") + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m scheduler.mqtt_api", description="Generate the MQTT API document."
    )
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--write", type=Path, metavar="PATH", help="write the document to PATH")
    group.add_argument("--check", type=Path, metavar="PATH", help="exit 1 if PATH is not up to date")
    args = parser.parse_args(argv)
    text = render_docs()
    if args.write is not None:
        args.write.write_text(text, encoding="utf-8")
    elif args.check is not None:
        current = args.check.read_text(encoding="utf-8") if args.check.exists() else ""
        if current != text:
            sys.stderr.write(
                f"{args.check} is out of date: run python -m scheduler.mqtt_api --write {args.check}\n"
            )
            return 1
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
