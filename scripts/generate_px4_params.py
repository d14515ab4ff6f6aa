"""Generate the mock's PX4 parameter table from a PX4-Autopilot source tree.

    python scripts/generate_px4_params.py PX4_SRC --commit HASH --date YYYY-MM-DD \
        [--out mock_vehicle/px4/data/px4_params.csv] \
        [--reference PX4_SRC/docs/en/advanced_config/parameter_reference.md]

PX4_SRC is a PX4-Autopilot checkout (only its `src/` is read). PX4 defines a
parameter in one of two ways, and this script reads both:

- a `PARAM_DEFINE_FLOAT(NAME, default);` / `PARAM_DEFINE_INT32(...)` in C, after a
  `/** ... */` comment whose `@min`, `@max`, `@unit` and `@group` tags carry the metadata;
- a `parameters:` block of a module's YAML config, where a name with `${i}` is
  expanded over `num_instances` from `instance_start`, and a list default is per instance.

Only the modules a multicopter runs in PX4's SITL build are read (`SOURCES`); fixed-wing,
rover, VTOL, boat, underwater, spacecraft and hardware-driver parameters are left out, as
are the per-board ones PX4's build generates (serial-port `*_CONFIG` baud params and the
actuator-output `PWM_*`/`SIM_GZ_*` function tables), which have no fixed definition in the
source. The mock never needs this script at run time: it reads the CSV it writes.
"""

from __future__ import annotations

import argparse
import csv
import io
import logging
import re
import sys
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final

import yaml

log = logging.getLogger("generate_px4_params")

# PX4 source folders (under src/) whose parameters a multicopter in SITL uses.
SOURCES: Final[tuple[str, ...]] = (
    "lib/battery",
    "lib/circuit_breaker",
    "lib/collision_prevention",
    "lib/systemlib",
    "lib/weather_vane",
    "modules/battery_status",
    "modules/commander",
    "modules/control_allocator",
    "modules/dataman",
    "modules/ekf2",
    "modules/events",
    "modules/flight_mode_manager",
    "modules/gyro_calibration",
    "modules/land_detector",
    "modules/load_mon",
    "modules/logger",
    "modules/manual_control",
    "modules/mavlink",
    "modules/mc_att_control",
    "modules/mc_hover_thrust_estimator",
    "modules/mc_pos_control",
    "modules/mc_rate_control",
    "modules/navigator",
    "modules/rc_update",
    "modules/sensors",
    "modules/simulation/battery_simulator",
)
# Files inside those folders that a multicopter build does not use.
EXCLUDED_FILES: Final[frozenset[str]] = frozenset(
    {
        "modules/land_detector/land_detector_params_fw.c",  # fixed-wing land detector
        "modules/navigator/vtol_takeoff_params.c",  # VTOL take-off mode
        "modules/rc_update/params_deprecated.c",  # kept by PX4 only to migrate old setups
        "modules/battery_status/analog_battery_params_deprecated.c",
    }
)
MAX_NAME_LEN: Final = 16  # MAVLink's PARAM_VALUE.param_id

_C_DEFINE: Final = re.compile(
    r"PARAM_DEFINE_(FLOAT|INT32)\s*\(\s*([A-Z_][A-Z0-9_]*)\s*,\s*([^,)\s]+)\s*\)\s*;"
)
_C_COMMENT: Final = re.compile(r"/\*\*(.*?)\*/", re.S)
_C_TAG: Final = re.compile(r"@([a-zA-Z_]+)[ \t]*([^\n]*)")
_YAML_TYPES: Final = {
    "float": "REAL32",
    "int32": "INT32",
    "enum": "INT32",
    "bitmask": "INT32",
    "boolean": "INT32",
}


@dataclass(frozen=True)
class ParamDef:
    """One parameter as PX4's source defines it."""

    name: str
    param_type: str  # REAL32 or INT32, as MAVLink names them
    default: float
    min: float | None
    max: float | None
    unit: str
    group: str
    source: str  # the PX4 file, relative to src/


def _c_number(text: str) -> float:
    """A C literal (`1.0f`, `-3`, `1e-3f`, `0x10`) as a number."""
    text = text.strip()
    if re.fullmatch(r"-?0[xX][0-9a-fA-F]+", text):
        return float(int(text, 16))
    return float(text.rstrip("fF"))


def _tag_number(tags: dict[str, str], name: str) -> float | None:
    raw = tags.get(name, "").split()
    if not raw:
        return None
    try:
        return _c_number(raw[0])
    except ValueError:
        return None


def parse_c(text: str, source: str) -> Iterator[ParamDef]:
    """`PARAM_DEFINE_*` in a C file, each with the tags of the doc comment right before it."""
    comments = {m.end(): m.group(1) for m in _C_COMMENT.finditer(text)}
    for m in _C_DEFINE.finditer(text):
        doc = next(
            (
                body
                for end, body in comments.items()
                if end <= m.start() and not text[end : m.start()].strip()
            ),
            "",
        )
        tags = {t: v.strip() for t, v in _C_TAG.findall(doc)}
        kind, name, default = m.groups()
        yield ParamDef(
            name,
            "REAL32" if kind == "FLOAT" else "INT32",
            _c_number(default),
            _tag_number(tags, "min"),
            _tag_number(tags, "max"),
            tags.get("unit", ""),
            tags.get("group", "Miscellaneous"),
            source,
        )


def _yaml_number(value: Any) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool):
        return float(value)
    if isinstance(value, int | float):
        return float(value)
    try:
        return _c_number(str(value))
    except ValueError:
        return None


def _expand(name: str, spec: dict[str, Any], group: str, source: str) -> Iterator[ParamDef]:
    param_type = _YAML_TYPES[str(spec["type"])]
    count = int(spec.get("num_instances", 1))
    start = int(spec.get("instance_start", 0))
    defaults = spec.get("default", 0)
    low, high = _yaml_number(spec.get("min")), _yaml_number(spec.get("max"))
    if spec["type"] == "bitmask":  # PX4's generator bounds a bitmask by its highest bit
        low = 0.0 if low is None else low
        high = float((1 << (max(int(b) for b in spec["bit"]) + 1)) - 1) if high is None else high
    for i in range(count):
        default = defaults[i] if isinstance(defaults, list) else defaults
        value = _yaml_number(default)
        if value is None:
            raise ValueError(f"{source}: {name} has no numeric default ({default!r})")
        yield ParamDef(
            name.replace("${i}", str(start + i)),
            param_type,
            value,
            low,
            high,
            str(spec.get("unit", "") or ""),
            group,
            source,
        )


def parse_yaml(text: str, source: str) -> Iterator[ParamDef]:
    """The `parameters:` groups of a PX4 module config."""
    config = yaml.safe_load(text) or {}
    for block in config.get("parameters", []) or []:
        group = str(block.get("group", "Miscellaneous"))
        for name, spec in (block.get("definitions") or {}).items():
            yield from _expand(str(name), spec, group, source)


def source_files(src: Path) -> Iterator[Path]:
    for folder in SOURCES:
        root = src / folder
        if not root.is_dir():
            raise FileNotFoundError(f"{root}: not in this PX4 tree")
        for path in sorted(root.rglob("*")):
            rel = path.relative_to(src).as_posix()
            if rel in EXCLUDED_FILES or not path.is_file() or "test" in path.name.lower():
                continue
            if path.suffix in (".c", ".cpp", ".h") or path.suffix == ".yaml":
                yield path


def collect(src: Path) -> list[ParamDef]:
    """Every parameter of `SOURCES`, sorted by name (PX4 lists them in that order too)."""
    found: dict[str, ParamDef] = {}
    for path in source_files(src):
        rel = path.relative_to(src).as_posix()
        text = path.read_text("utf-8", errors="replace")
        if path.suffix == ".yaml":
            if "parameters:" not in text:
                continue
            defs: Iterable[ParamDef] = parse_yaml(text, rel)
        elif "PARAM_DEFINE_" in text:
            defs = parse_c(text, rel)
        else:
            continue
        for d in defs:
            if len(d.name) > MAX_NAME_LEN:
                raise ValueError(f"{rel}: {d.name} is longer than {MAX_NAME_LEN} characters")
            if d.name in found and found[d.name] != d:
                raise ValueError(f"{d.name} is defined in {found[d.name].source} and {rel}")
            found[d.name] = d
    return [found[n] for n in sorted(found)]


def _cell(value: float | None, param_type: str) -> str:
    if value is None:
        return ""
    if param_type == "INT32":
        return str(int(value))
    return repr(float(value))


def render(defs: list[ParamDef], commit: str, date: str) -> str:
    out = io.StringIO()
    out.write(
        "# PX4 parameters the mock serves: name, MAVLink type, default, min/max (blank: none), unit, group.\n"
        f"# Generated by scripts/generate_px4_params.py from PX4-Autopilot commit {commit} ({date});\n"
        "# do not edit by hand. The mock's airframe profile (mock_vehicle/px4/params.py) applies\n"
        "# its own values over these defaults at start, as a PX4 airframe file does.\n"
    )
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["name", "type", "default", "min", "max", "unit", "group"])
    for d in defs:
        writer.writerow(
            [d.name, d.param_type, _cell(d.default, d.param_type), _cell(d.min, d.param_type),
             _cell(d.max, d.param_type), d.unit, d.group]
        )  # fmt: skip
    return out.getvalue()


_REF_HEADING: Final = re.compile(r"^### (\S+) \(`(FLOAT|INT32)`\)")
_REF_ENUM_DEFAULT: Final = re.compile(r"\((-?\d+)\)$")


def _ref_number(cell: str) -> float | None:
    cell = cell.replace("&nbsp;", "").strip()
    enum = _REF_ENUM_DEFAULT.search(cell)  # an enum's default reads "Enabled (1)"
    return None if not cell else float(enum.group(1) if enum else cell)


def check_reference(defs: list[ParamDef], reference: Path) -> list[str]:
    """Differences from PX4's own generated parameter reference (its docs'
    `parameter_reference.md`): type, default, min, max and unit of each parameter."""
    table: dict[str, tuple[str, list[str]]] = {}
    heading: tuple[str, str] | None = None
    for line in reference.read_text("utf-8").splitlines():
        m = _REF_HEADING.match(line)
        if m:
            heading = (m.group(1), m.group(2))
        elif heading and line.startswith("| ") and not line.startswith(("| Reboot", "| ---")):
            table[heading[0]] = (heading[1], [c.strip() for c in line.strip("|").split("|")])
            heading = None
    problems: list[str] = []
    for d in defs:
        if d.name not in table:
            problems.append(f"{d.name}: not in the reference")
            continue
        ref_type, (_, low, high, _, default, unit) = table[d.name]
        ours = (d.param_type, d.default, d.min, d.max, d.unit)
        theirs = ("REAL32" if ref_type == "FLOAT" else "INT32", _ref_number(default), _ref_number(low),
                  _ref_number(high), unit.replace("&nbsp;", "").strip())  # fmt: skip
        if ours != theirs:
            problems.append(f"{d.name}: generated {ours}, reference {theirs}")
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("px4_src", type=Path, help="a PX4-Autopilot checkout")
    parser.add_argument("--commit", required=True, help="the PX4-Autopilot commit the tree is")
    parser.add_argument("--date", required=True, help="that commit's date (YYYY-MM-DD)")
    parser.add_argument("--out", type=Path, default=Path("mock_vehicle/px4/data/px4_params.csv"))
    parser.add_argument(
        "--reference", type=Path, help="PX4's docs/en/advanced_config/parameter_reference.md to check against"
    )
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    defs = collect(args.px4_src / "src")
    if args.reference is not None:
        problems = check_reference(defs, args.reference)
        for problem in problems:
            log.error("%s", problem)
        if problems:
            return 1
        log.info("all %d parameters agree with %s", len(defs), args.reference)
    args.out.write_text(render(defs, args.commit, args.date), "utf-8")
    log.info("%d parameters written to %s", len(defs), args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
