"""The files generated from the config schema (:mod:`mptf_ros.config`): the parameter YAML
of each node (``config/place_recognizer.yaml``, ``config/pose_graph.yaml``, also what
``mptf replay`` writes as ``config.yaml``) and the README's parameter tables. Regenerate with
``python -m mptf_ros.config_files``; the tests compare them with the committed files."""

from __future__ import annotations

from dataclasses import fields, is_dataclass
from pathlib import Path
from typing import Any

from mptf_ros.config import PoseGraphConfig, RecognizerConfig, _sections

__all__ = ["parameter_table", "render_yaml", "write_generated_files", "POSE_GRAPH_DOC", "POSE_GRAPH_TABLE_MARK"]

#: The first line of every README parameter table.
TABLE_HEADER = "| parameter | type | default | accepted | meaning |"
#: The line just above the pose_graph node's parameter table.
POSE_GRAPH_TABLE_MARK = "<!-- generated: pose_graph parameters (python -m mptf_ros.config_files) -->"
#: The page that holds the pose_graph node's parameter table.
POSE_GRAPH_DOC = "docs/verification-and-pose-graph.md"
#: The schemas, by what their YAML file is for (the first comment line of :func:`render_yaml`).
_TITLES = {
    RecognizerConfig: "the mptf_ros place_recognizer node and of `mptf replay --config`",
    PoseGraphConfig: "the mptf_ros pose_graph node (`ros2 launch mptf_ros pose_graph.launch.py`)",
}


def parameter_table(schema: type = RecognizerConfig) -> str:
    """A README parameter table (markdown) of ``schema``: name, type, default, accepted values,
    meaning, generated from the schema so the README cannot drift from it (a test compares them)."""
    rows = [TABLE_HEADER, "| --- | --- | --- | --- | --- |"]
    for section, prefix in _sections(schema()):
        for f in fields(section):
            value = getattr(section, f.name)
            if is_dataclass(value):
                continue
            kind = ("bool" if isinstance(value, bool) else "int" if isinstance(value, int) else "double"
                    if isinstance(value, float) else f"double[{len(value)}]" if isinstance(value, list) else "string")
            meta = f.metadata
            if meta.get("choices"):
                accepted = " \\| ".join(meta["choices"])
            elif meta.get("low") is not None:
                accepted = f"{meta['low']:g} .. {meta['high']:g}"
            else:
                accepted = {"topic": "a topic name", "topic_or_empty": "a topic name or empty", "device": "auto, cpu, cuda[:N]",
                            "pose6": "6 finite numbers", "sigmas2": "2 positive numbers"}.get(meta.get("check") or "", "")
            default = f"`{_cell(value)}`" + "".join(f" ({mode}: `{_cell(v)}`)" for mode, v in meta["mode_defaults"].items())
            help_text = meta["help"].replace("|", "\\|") + (" (node only)" if meta.get("node_only") else "")
            rows.append(f"| `{prefix}{f.name}` | {kind} | {default} | {accepted} | {help_text} |")
    return "\n".join(rows) + "\n"


def _cell(value: Any) -> str:
    return _yaml_value(value) if not isinstance(value, str) or value else '""'


def _yaml_value(value: Any) -> str:
    import json

    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)  # always with a decimal point: ROS reads it as a double
    if isinstance(value, list):
        return "[" + ", ".join(_yaml_value(float(v)) for v in value) + "]"
    if isinstance(value, str):
        return json.dumps(value) if value == "" or not value.replace("/", "").replace("_", "").isalnum() else value
    return str(value)


def render_yaml(cfg: Any = None, ros: bool = True, mode_neutral: bool = False) -> str:
    """The config (:class:`RecognizerConfig` when none, or a :class:`PoseGraphConfig`) as
    commented YAML: the node's parameter file (``ros``, under ``/**: ros__parameters:``) or a
    plain mapping (the ``config.yaml`` written by replay, every value as it was used).
    ``mode_neutral``: a setting whose default depends on ``mode`` is written as a comment, so
    that the file brings the defaults of whichever mode it is used with."""
    cfg = cfg or RecognizerConfig()
    indent = "    " if ros else ""
    lines = [
        f"# Parameters of {_TITLES[type(cfg)]}.",
        "# Every setting with its default; generated from mptf_ros/config.py (one schema).",
    ]
    if ros:
        lines += ["/**:", "  ros__parameters:"]
    def setting(at: str, field: Any, value: Any, tag: str = "") -> None:
        lines.append(f"{at}# {field.metadata['help']}{tag}")
        by_mode = field.metadata.get("mode_defaults") or {}
        if mode_neutral and by_mode:
            modes = ", ".join(f"{m} {_yaml_value(v)}" for m, v in by_mode.items())
            lines.append(f"{at}# {field.name}: {_yaml_value(value)}  (by mode: mapping {_yaml_value(value)}, {modes}; "
                         "uncomment to fix it for every mode)")
        else:
            lines.append(f"{at}{field.name}: {_yaml_value(value)}")

    for f in fields(cfg):
        value = getattr(cfg, f.name)
        if is_dataclass(value):
            lines.append(f"{indent}# {f.metadata['help']}")
            lines.append(f"{indent}{f.name}:")
            for g in fields(value):
                setting(indent + "  ", g, getattr(value, g.name))
        else:
            setting(indent, f, value, " (node only)" if f.metadata.get("node_only") else "")
    return "\n".join(lines) + "\n"


def _replace_table(text: str, table: str, after: str | None = None) -> str:
    """``text`` with the parameter table that comes first (after the line ``after``, when
    given) replaced by ``table``; a table ends at the first blank line."""
    start = text.index(TABLE_HEADER, text.index(after) + len(after) if after else 0)
    end = text.index("\n\n", start)
    return text[:start] + table.rstrip("\n") + text[end:]


def write_generated_files(repo: Path | None = None) -> list[Path]:
    """Write what is generated from the schemas: ``config/place_recognizer.yaml``,
    ``config/pose_graph.yaml``, the place_recognizer's parameter table (the README's first
    table) and the pose_graph node's (in :data:`POSE_GRAPH_DOC`, after
    :data:`POSE_GRAPH_TABLE_MARK`).
    ``python -m mptf_ros.config_files`` after changing a setting."""
    repo = repo or Path(__file__).resolve().parents[1]
    yaml_path = repo / "config" / "place_recognizer.yaml"
    yaml_path.write_text(render_yaml(mode_neutral=True))
    pose_graph_yaml = repo / "config" / "pose_graph.yaml"
    pose_graph_yaml.write_text(render_yaml(PoseGraphConfig()))
    readme = repo / "README.md"
    readme.write_text(_replace_table(readme.read_text(), parameter_table()))
    doc = repo / POSE_GRAPH_DOC
    doc.write_text(_replace_table(doc.read_text(), parameter_table(PoseGraphConfig), after=POSE_GRAPH_TABLE_MARK))
    return [yaml_path, pose_graph_yaml, readme, doc]


if __name__ == "__main__":  # python -m mptf_ros.config_files: the generated YAML files and README tables
    for written in write_generated_files():
        print(f"wrote {written}")
