"""The import rules that keep the architecture what the folders say (README, Layout), read from the code."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported(path: Path) -> set[str]:
    """Every module a file imports (absolute names; its relative imports resolved), anywhere in it."""
    tree = ast.parse(path.read_text(), str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join(parts + ([base] if base else []))
            names.add(base)
            names.update(f"{base}.{a.name}" for a in node.names)
    return names


def offending(folder: str, forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    out = {}
    for path in sorted((ROOT / folder).rglob("*.py")):
        bad = sorted(n for n in imported(path) if any(n == f or n.startswith(f + ".") for f in forbidden))
        if bad:
            out[str(path.relative_to(ROOT))] = bad
    return out


def test_the_steps_import_no_zenoh_msgpack_mcap_messages_or_outer_layers():
    assert offending("common/detect", ("zenoh", "msgpack", "mcap", "common.wire", "common.recording",
                                       "stages", "launcher", "bench")) == {}


def test_common_imports_no_stage_launcher_or_benchmark_and_opens_no_zenoh_session_outside_the_wire():
    assert offending("common", ("stages", "launcher", "bench")) == {}
    uses_zenoh = offending("common", ("zenoh",))
    assert set(uses_zenoh) <= {"common/wire/rmw_zenoh.py"}, uses_zenoh


def test_stages_never_import_the_launcher_or_the_benchmarks():
    assert offending("stages", ("launcher", "bench")) == {}
