"""The package's layout: layers that only import downwards, no import cycle, the core free of
ROS, one home for each shared concept, the contract's import paths, and docs whose links
resolve. Static checks on the source (ast), plus one subprocess for the ROS-free import."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "mptf_ros"

#: Lowest first. A module may import its own layer and the layers below, never one above.
LAYERS: list[tuple[str, ...]] = [
    ("poses", "config", "config_files", "loop_candidates"),  # foundations: schemas, pose maths, the message layout
    ("sensors",),  # decoding, presets, detection
    ("model", "database", "world", "gate", "datasets"),
    ("descriptors",),  # cloud -> vector + signature (uses model)
    ("verification",),  # GICP checks (uses the signatures)
    ("recognizer", "live", "map_pose"),  # the core that ties them together
    ("evaluation", "training"),
    ("mapping",),  # pose graph, odometry, slam (drives the recognizer)
    ("replay",),  # a bag through the recognizer, graded and optimised
    ("ros",),  # the rclpy nodes
    ("bench", "cli"),  # what users run
    ("pointcloud", "projection", "pose_graph"),  # contract import paths (re-exports only)
]
#: Contract paths kept for outside callers (SPEC): nothing inside the package imports them.
CONTRACT_SHIMS = ("mptf_ros.pointcloud", "mptf_ros.projection", "mptf_ros.pose_graph")


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


MODULES = {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _imports(path: Path) -> set[str]:
    """Every mptf_ros module ``path`` imports, at any level (function bodies and
    ``TYPE_CHECKING`` blocks included); ``from pkg import sub`` counts as ``pkg.sub``."""
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            assert node.level == 0, f"{path}: relative import (use absolute mptf_ros imports)"
            if node.module and node.module.split(".")[0] == "mptf_ros":
                for alias in node.names:
                    full = f"{node.module}.{alias.name}"
                    out.add(full if full in MODULES else node.module)
        elif isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "mptf_ros"}
    return out


GRAPH = {name: _imports(path) - {name} for name, path in MODULES.items()}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if len(parts) < 2:
        return None  # the package itself
    for level, rooms in enumerate(LAYERS):
        if parts[1] in rooms:
            return level
    raise AssertionError(f"{module} belongs to no layer of test_layout.LAYERS: add its room there")


def test_every_module_is_in_a_layer_and_imports_only_downwards() -> None:
    upward = []
    for module, deps in GRAPH.items():
        own = _layer(module)
        for dep in deps:
            theirs = _layer(dep)
            if own is not None and theirs is not None and theirs > own:
                upward.append(f"{module} (layer {own}) imports {dep} (layer {theirs})")
    assert not upward, "\n".join(sorted(upward))


def test_no_import_cycle_including_type_checking_and_lazy_imports() -> None:
    # A package's __init__ re-exports its modules; a module importing its own package's
    # __init__ would close a cycle, so the graph keeps those edges.
    state: dict[str, int] = {}
    cycles: list[list[str]] = []

    def visit(node: str, stack: list[str]) -> None:
        state[node] = 1
        for dep in sorted(GRAPH.get(node, ())):
            if dep not in GRAPH:
                continue
            if state.get(dep) == 1:
                cycles.append(stack[stack.index(dep):] + [dep])
            elif dep not in state:
                visit(dep, stack + [dep])
        state[node] = 2

    for module in sorted(GRAPH):
        if module not in state:
            visit(module, [module])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_nothing_inside_imports_the_contract_shims() -> None:
    users = [f"{m} imports {d}" for m, deps in GRAPH.items() for d in deps if d in CONTRACT_SHIMS]
    assert not users, "\n".join(users) + "\n(import from the module that defines the name)"


def test_the_core_imports_no_ros() -> None:
    """Every module but the rclpy nodes and the live bench that drives one imports without
    ROS (the CLI imports those only inside the commands that need them): one subprocess
    imports them all."""
    core = sorted(m for m in MODULES if not m.startswith(("mptf_ros.ros", "mptf_ros.bench.live")))
    code = (
        "import importlib, sys\n"
        f"for name in {core!r}:\n"
        "    importlib.import_module(name)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('rclpy', 'std_msgs', 'sensor_msgs', 'rosidl_runtime_py'))\n"
        "print(bad)\n"
        "sys.exit(1 if bad else 0)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr


def _definitions(pattern: str) -> list[str]:
    rx = re.compile(pattern)
    return [f"{p.relative_to(REPO)}:{i}" for p in MODULES.values()
            for i, line in enumerate(p.read_text().splitlines(), 1) if rx.search(line)]


@pytest.mark.parametrize("pattern, home", [
    (r"np\.trace\(\w+(\[:3, :3\])?\) - 1", "mptf_ros/poses.py"),  # the rotation angle
    (r"% \(2(\.0)? \* (math|np)\.pi\) - (math|np)\.pi", "mptf_ros/poses.py"),  # angle wrapping
    (r"^def (yaw_matrix|wrap_angle|rotation_angle|relative_in_base|relative_in_lidar|invert)\(", "mptf_ros/poses.py"),
    (r"\bumeyama_alignment\b|\.align\(ref", "mptf_ros/evaluation/trajectory_error.py"),  # trajectory alignment
    (r"\"/mptf/loop_candidates\"", "mptf_ros/config.py"),  # the candidates topic: a parameter's default
    (r"\"shared\"\s*/\s*\"data\"", "mptf_ros/datasets/real_scans.py"),  # where ../shared/data lies
])
def test_each_shared_concept_has_one_home(pattern: str, home: str) -> None:
    found = _definitions(pattern)
    assert found and {f.split(":")[0] for f in found} == {home}, found


def test_public_class_names_are_unique() -> None:
    seen: dict[str, list[str]] = {}
    for name, path in MODULES.items():
        for node in ast.parse(path.read_text()).body:
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_"):
                seen.setdefault(node.name, []).append(name)
    assert not {k: v for k, v in seen.items() if len(v) > 1}


def test_module_file_names_are_unique_across_rooms() -> None:
    """Two files of one name in two rooms (two ``protocols.py``) make a newcomer guess. The
    command rooms (``cli``, ``bench``) name their files after what they run, and the contract
    paths re-export a module of the same name."""
    allowed = {"__init__", "base", "config", "pointcloud", "projection", "pose_graph"}  # a room's interface and settings
    seen: dict[str, list[str]] = {}
    for name in MODULES:
        if name.startswith(("mptf_ros.cli.", "mptf_ros.bench.")):
            continue
        leaf = name.rsplit(".", 1)[-1]
        seen.setdefault(leaf, []).append(name)
    twice = {k: v for k, v in seen.items() if len(v) > 1 and k not in allowed}
    assert not twice, twice


CONTRACT = {  # SPEC's import paths of its contract names
    "mptf_ros.pointcloud": ["Cloud", "cloud_from_msg", "load_scan"],
    "mptf_ros.projection": ["SensorConfig", "range_image", "ndt_bev", "standard_bev", "azimuth_columns"],
    "mptf_ros.model": ["ModelConfig", "MPTFNet", "export_torchscript", "load_model"],
    "mptf_ros.database": ["DescriptorDatabase"],
    "mptf_ros.recognizer": ["PlaceRecognizer"],
    "mptf_ros.loop_candidates": ["decode", "LoopCandidate"],
    "mptf_ros.verification": ["relative_yaw", "refine"],
    "mptf_ros.pose_graph": ["PoseGraph"],
}


@pytest.mark.parametrize("module", sorted(CONTRACT))
def test_contract_names_import_from_the_paths_spec_gives(module: str) -> None:
    import importlib

    mod = importlib.import_module(module)
    missing = [n for n in CONTRACT[module] if not hasattr(mod, n)]
    assert not missing, f"{module} lacks {missing}"


def test_no_spec_section_references_in_the_code() -> None:
    """The contract document is not in the repository: the code says what it means in words."""
    found = _definitions(r"\bSPEC\s+\d") + [
        f"{p.relative_to(REPO)}:{i}" for p in sorted((REPO / "test").glob("*.py"))
        for i, line in enumerate(p.read_text().splitlines(), 1) if re.search(r"\bSPEC\s+\d", line)]
    assert not found, found


def _links(markdown: Path) -> list[tuple[str, str]]:
    text = markdown.read_text()
    return [(m.group(1), m.group(2)) for m in re.finditer(r"\[([^\]]*)\]\(([^)\s]+)\)", text)]


@pytest.mark.parametrize("doc", ["README.md", "models/README.md", *sorted(str(p.relative_to(REPO)) for p in (REPO / "docs").glob("*.md"))])
def test_every_relative_link_in_the_docs_resolves(doc: str) -> None:
    path = REPO / doc
    broken = []
    for text, target in _links(path):
        if re.match(r"^[a-z]+://|^mailto:", target):
            continue
        file, _, anchor = target.partition("#")
        dest = (path.parent / file).resolve() if file else path
        if not dest.exists():
            broken.append(f"[{text}]({target}): no {dest.relative_to(REPO) if dest.is_relative_to(REPO) else dest}")
            continue
        if anchor and dest.suffix == ".md":
            slugs = {_slug(h) for h in re.findall(r"^#+\s+(.*)$", dest.read_text(), flags=re.M)}
            if anchor not in slugs:
                broken.append(f"[{text}]({target}): no heading #{anchor} in {dest.name}")
    assert not broken, "\n".join(broken)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    s = re.sub(r"[`*]", "", heading.strip().lower())
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def test_readme_is_short() -> None:
    lines = (REPO / "README.md").read_text().count("\n")
    assert lines < 400, f"README.md has {lines} lines: move reference material to docs/"
