"""The MQTT API: topics, payload parsing and its rejection reasons, schemas, the generated doc."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from pydantic import ValidationError

from scheduler.mqtt_api import (
    EXAMPLES,
    MAX_PAYLOAD_BYTES,
    PAYLOAD_MODELS,
    TASK_STATES,
    DecisionMsg,
    PayloadError,
    TaskCancel,
    TaskStatusMsg,
    TaskSubmit,
    Topics,
    VehicleStateMsg,
    json_schemas,
    main,
    parse_cancel,
    parse_submit,
    render_docs,
)

DOC = Path(__file__).resolve().parents[1] / "docs" / "mqtt-api.md"

GOOD: dict[str, Any] = {"id": "t-1", "lat": 47.39, "lon": 8.54, "deadline_in_s": 600}


def payload(**changes: Any) -> bytes:
    data = {**GOOD, **changes}
    return json.dumps({k: v for k, v in data.items() if v is not ...}).encode()


def rejection(raw: bytes) -> PayloadError:
    with pytest.raises(PayloadError) as info:
        parse_submit(raw)
    return info.value


# --- topics ------------------------------------------------------------------------------------


def test_topics() -> None:
    t = Topics("demo")
    assert t.submit == "uavsched/demo/tasks/submit"
    assert t.cancel == "uavsched/demo/tasks/cancel"
    assert t.rejected == "uavsched/demo/tasks/rejected"
    assert t.events == "uavsched/demo/events"
    assert t.status("t-1") == "uavsched/demo/tasks/t-1/status"
    assert t.vehicle_state("uav-2") == "uavsched/demo/vehicles/uav-2/state"
    assert t.status_filter == "uavsched/demo/tasks/+/status"
    assert t.vehicle_state_filter == "uavsched/demo/vehicles/+/state"


def test_ids_back_from_topics() -> None:
    t = Topics("demo")
    assert t.task_id_from_status_topic(t.status("a.b_c-1")) == "a.b_c-1"
    assert t.vehicle_id_from_state_topic(t.vehicle_state("uav-2")) == "uav-2"
    for topic in (
        t.submit,
        "uavsched/other/tasks/t-1/status",
        "uavsched/demo/tasks/a/b/status",
        "uavsched/demo/tasks//status",
        t.vehicle_state("uav-2"),
    ):
        assert t.task_id_from_status_topic(topic) is None, topic


@pytest.mark.parametrize("bad", ["", "a/b", "+", "#", "x" * 65, "sp ace"])
def test_topics_refuse_ids_that_break_topics(bad: str) -> None:
    with pytest.raises(ValueError, match="not usable in a topic"):
        Topics(bad)
    with pytest.raises(ValueError, match="not usable in a topic"):
        Topics("demo").status(bad)


def test_topics_is_frozen() -> None:
    t = Topics("demo")
    with pytest.raises(AttributeError):
        t.fleet_id = "other"  # type: ignore[misc]


# --- parsing -----------------------------------------------------------------------------------


def test_parse_submit_defaults() -> None:
    task = parse_submit(payload())
    assert task == TaskSubmit(id="t-1", lat=47.39, lon=8.54, deadline_in_s=600.0)
    assert (task.alt, task.service_s, task.priority, task.deadline) == (30.0, 0.0, 1, None)
    absolute = parse_submit(payload(deadline=1.8e9, deadline_in_s=...))
    assert absolute.deadline == 1.8e9
    assert absolute.deadline_in_s is None


def test_parse_cancel() -> None:
    assert parse_cancel(b'{"id": "t-1"}') == TaskCancel(id="t-1")
    with pytest.raises(PayloadError) as info:
        parse_cancel(b'{"id": "t-1", "why": "changed my mind"}')
    assert (info.value.reason, info.value.task_id) == ("unknown field 'why'", "t-1")


@pytest.mark.parametrize(
    ("raw", "reason", "task_id"),
    [
        (
            b"{",
            "not valid JSON: Expecting property name enclosed in double quotes: line 1 column 2 (char 1)",
            None,
        ),
        (b"", "not valid JSON: Expecting value: line 1 column 1 (char 0)", None),
        (b"\xff\xfe\xfa", "not valid JSON: the payload is not UTF-8 text", None),
        (b'{"id": "t-1", "lat": NaN}', "not valid JSON: NaN is not allowed", None),
        (b"[1, 2]", "the payload must be a JSON object, not list", None),
        (payload(lat=...), "missing field 'lat'", "t-1"),
        (payload(lat=..., lon=...), "missing field 'lat'; missing field 'lon'", "t-1"),
        (payload(id=...), "missing field 'id'", None),
        (payload(lat=90.5), "lat: Input should be less than or equal to 90", "t-1"),
        (payload(lon=-181), "lon: Input should be greater than or equal to -180", "t-1"),
        (payload(alt=0.5), "alt: Input should be greater than or equal to 1", "t-1"),
        (payload(alt=501), "alt: Input should be less than or equal to 500", "t-1"),
        (payload(service_s=3601), "service_s: Input should be less than or equal to 3600", "t-1"),
        (payload(priority=6), "priority: Input should be less than or equal to 5", "t-1"),
        (payload(priority=2.0), "priority: Input should be a valid integer", "t-1"),
        (payload(lat="47.39"), "lat: Input should be a valid number", "t-1"),
        (payload(deadline_in_s=0), "deadline_in_s: Input should be greater than 0", "t-1"),
        (payload(deadline=1.8e9), "give exactly one of deadline and deadline_in_s", "t-1"),
        (payload(deadline_in_s=...), "give exactly one of deadline and deadline_in_s", "t-1"),
        (payload(colour="red"), "unknown field 'colour'", "t-1"),
        (payload(id="a/b"), "id: String should match pattern '^[A-Za-z0-9_.-]{1,64}$'", None),
        (payload(id="x" * 65), "id: String should match pattern '^[A-Za-z0-9_.-]{1,64}$'", None),
        (payload(id=7), "id: Input should be a valid string", None),
    ],
)
def test_rejection_reasons(raw: bytes, reason: str, task_id: str | None) -> None:
    err = rejection(raw)
    assert err.reason == reason
    assert str(err) == reason
    assert err.task_id == task_id
    assert isinstance(err, ValueError)


def test_oversized_payload_is_refused_before_parsing() -> None:
    raw = b"{" + b" " * (20000 - 2) + b"}"
    err = rejection(raw)
    assert err.reason == f"payload is 20000 bytes; the limit is {MAX_PAYLOAD_BYTES}"
    assert err.task_id is None
    # the limit itself is allowed
    padded = payload()[:-1] + b" " * (MAX_PAYLOAD_BYTES - len(payload())) + b"}"
    assert len(padded) == MAX_PAYLOAD_BYTES
    assert parse_submit(padded).id == "t-1"


def test_many_errors_are_summarised() -> None:
    err = rejection(b'{"id": "t-1", "a": 1, "b": 2, "c": 3, "d": 4}')
    assert err.reason.count(";") == 2
    assert err.reason.endswith("more)")


def test_status_and_state_models() -> None:
    for state in TASK_STATES:
        TaskStatusMsg(id="t-1", state=state, at=1.0)
    with pytest.raises(ValidationError):
        TaskStatusMsg.model_validate({"id": "t-1", "state": "lost", "at": 1.0})
    with pytest.raises(ValidationError):
        DecisionMsg.model_validate({"at": 1.0, "mission_s": 2.0, "vehicle": "uav-1", "action": "dance"})
    with pytest.raises(ValidationError):
        VehicleStateMsg.model_validate_json(
            EXAMPLES[VehicleStateMsg].model_dump_json().replace("true", '"yes"')
        )


@pytest.mark.parametrize("model", PAYLOAD_MODELS, ids=lambda m: m.__name__)
def test_examples_round_trip(model: type[Any]) -> None:
    example = EXAMPLES[model]
    assert isinstance(example, model)
    assert model.model_validate_json(example.model_dump_json()) == example


# --- schemas and the document --------------------------------------------------------------------


def test_json_schemas() -> None:
    schemas = json_schemas()
    assert set(schemas) == {m.__name__ for m in PAYLOAD_MODELS}
    submit = schemas["TaskSubmit"]
    assert submit["additionalProperties"] is False
    assert set(submit["required"]) == {"id", "lat", "lon"}
    assert submit["properties"]["lat"]["maximum"] == 90
    assert submit["properties"]["priority"]["type"] == "integer"
    status = schemas["TaskStatusMsg"]["properties"]["state"]
    assert status["enum"] == list(TASK_STATES)
    json.dumps(schemas)  # plain JSON


def test_docs_are_up_to_date() -> None:
    assert (
        DOC.read_text(encoding="utf-8") == render_docs()
    ), "docs/mqtt-api.md is stale: run python -m scheduler.mqtt_api --write docs/mqtt-api.md"


def test_docs_cover_every_topic_and_model() -> None:
    text = render_docs()
    for model in PAYLOAD_MODELS:
        assert f"### {model.__name__}" in text
    for topic in (
        "tasks/submit",
        "tasks/cancel",
        "tasks/<id>/status",
        "tasks/rejected",
        "vehicles/<id>/state",
    ):
        assert f"`{topic}`" in text


def test_generator_command(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    target = tmp_path / "api.md"
    assert main(["--write", str(target)]) == 0
    assert target.read_text(encoding="utf-8") == render_docs()
    assert main(["--check", str(target)]) == 0
    target.write_text("old\n", encoding="utf-8")
    assert main(["--check", str(target)]) == 1
    assert "out of date" in capsys.readouterr().err
