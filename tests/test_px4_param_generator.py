"""scripts/generate_px4_params.py reads PX4's two ways of defining a parameter as PX4's build does."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "generate_px4_params.py"


def _load() -> ModuleType:
    spec = importlib.util.spec_from_file_location("generate_px4_params", SCRIPT)
    assert spec is not None
    assert spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up by name
    spec.loader.exec_module(module)
    return module


gen = _load()

C_SOURCE = """
/**
 * Default horizontal velocity in autonomous modes
 *
 * @unit m/s
 * @min 3.0
 * @max 20.0
 * @decimal 1
 * @group Multicopter Position Control
 */
PARAM_DEFINE_FLOAT(MPC_XY_CRUISE, 5.0f);

/**
 * Undocumented range
 */
PARAM_DEFINE_INT32(COM_RC_IN_MODE, 3);

PARAM_DEFINE_INT32(NO_COMMENT, 0x10);
"""

YAML_SOURCE = """
module_name: battery
parameters:
    - group: Battery Calibration
      definitions:
        BAT${i}_V_EMPTY:
            description: {short: Empty cell voltage}
            type: float
            unit: V
            num_instances: 3
            instance_start: 1
            default: [3.6, 3.5, 3.4]
        BAT${i}_SOURCE:
            description: {short: Source}
            type: enum
            values: {0: Power Module, 1: External}
            num_instances: 2
            instance_start: 1
            default: 0
    - group: Geometry
      definitions:
        CA_R_REV:
            description: {short: Reversible motors}
            type: bitmask
            bit: {0: Motor 1, 11: Motor 12}
            default: 0
        CA_AIRFRAME:
            description: {short: Airframe}
            type: boolean
            default: true
"""


def test_a_c_definition_takes_the_tags_of_its_doc_comment() -> None:
    defs = {d.name: d for d in gen.parse_c(C_SOURCE, "x_params.c")}
    cruise = defs["MPC_XY_CRUISE"]
    assert (cruise.param_type, cruise.default, cruise.min, cruise.max, cruise.unit, cruise.group) == (
        "REAL32", 5.0, 3.0, 20.0, "m/s", "Multicopter Position Control"
    )  # fmt: skip
    assert (defs["COM_RC_IN_MODE"].param_type, defs["COM_RC_IN_MODE"].min) == ("INT32", None)
    assert defs["COM_RC_IN_MODE"].group == "Miscellaneous"  # PX4's group for an untagged one
    assert defs["NO_COMMENT"].default == 16.0


def test_yaml_instances_expand_with_their_own_defaults_and_a_bitmask_is_bounded_by_its_bits() -> None:
    defs = {d.name: d for d in gen.parse_yaml(YAML_SOURCE, "module.yaml")}
    assert [defs[f"BAT{i}_V_EMPTY"].default for i in (1, 2, 3)] == [3.6, 3.5, 3.4]
    assert "BAT0_V_EMPTY" not in defs
    assert "BAT3_SOURCE" not in defs
    assert defs["BAT2_SOURCE"].param_type == "INT32"
    assert (defs["CA_R_REV"].min, defs["CA_R_REV"].max) == (0.0, 4095.0)  # bits 0…11
    assert (defs["CA_AIRFRAME"].param_type, defs["CA_AIRFRAME"].default) == ("INT32", 1.0)


def test_the_reference_check_names_each_difference(tmp_path: Path) -> None:
    reference = tmp_path / "parameter_reference.md"
    reference.write_text(
        "### MPC_XY_CRUISE (`FLOAT`) {#MPC_XY_CRUISE}\n\nDefault velocity.\n\n"
        "| Reboot | minValue | maxValue | increment | default | unit |\n"
        "| ------ | -------- | -------- | --------- | ------- | ---- |\n"
        "| &nbsp; | 3        | 20       | 1         | 5.      | m/s  |\n\n"
        "### COM_RC_IN_MODE (`INT32`) {#COM_RC_IN_MODE}\n\n"
        "| Reboot | minValue | maxValue | increment | default | unit |\n"
        "| ------ | -------- | -------- | --------- | ------- | ---- |\n"
        "| &nbsp; |          |          |           | Stick input disabled (4) | |\n",
        "utf-8",
    )
    defs = list(gen.parse_c(C_SOURCE, "x_params.c"))
    problems = gen.check_reference(defs, reference)
    assert problems == [
        "COM_RC_IN_MODE: generated ('INT32', 3.0, None, None, ''), reference ('INT32', 4.0, None, None, '')",
        "NO_COMMENT: not in the reference",
    ]


def test_the_table_is_written_sorted_with_the_commit_and_read_back_by_the_mock(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from mock_vehicle.px4.params import parse_param_specs

    (tmp_path / "src" / "modules" / "m").mkdir(parents=True)
    (tmp_path / "src" / "modules" / "m" / "m_params.c").write_text(C_SOURCE, "utf-8")
    (tmp_path / "src" / "modules" / "m" / "module.yaml").write_text(YAML_SOURCE, "utf-8")
    out = tmp_path / "px4_params.csv"
    monkeypatch.setattr(gen, "SOURCES", ("modules/m",))
    assert gen.main([str(tmp_path), "--commit", "a" * 40, "--date", "2026-03-02", "--out", str(out)]) == 0
    text = out.read_text("utf-8")
    assert f"PX4-Autopilot commit {'a' * 40} (2026-03-02)" in text
    specs = parse_param_specs(text.splitlines(), "px4_params.csv")
    assert [s.name for s in specs] == sorted(s.name for s in specs)
    cruise = next(s for s in specs if s.name == "MPC_XY_CRUISE")
    assert (cruise.default, cruise.min, cruise.max, cruise.unit) == (5.0, 3.0, 20.0, "m/s")


def test_one_name_defined_twice_differently_is_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "modules" / "m").mkdir(parents=True)
    (tmp_path / "modules" / "m" / "a_params.c").write_text("PARAM_DEFINE_INT32(X_A, 1);", "utf-8")
    (tmp_path / "modules" / "m" / "b_params.c").write_text("PARAM_DEFINE_INT32(X_A, 2);", "utf-8")
    monkeypatch.setattr(gen, "SOURCES", ("modules/m",))
    with pytest.raises(ValueError, match="X_A is defined in"):
        gen.collect(tmp_path)
