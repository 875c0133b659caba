"""The shared test code keeps its shape: tests and benchmarks take helpers from `tests.support`
only, never from another test module, and the GLB packer and splitter agree with each other."""

from __future__ import annotations

import ast
import struct
from pathlib import Path

import pytest

from tests.support.gltf import CHUNK_BIN, CHUNK_JSON, GLB_MAGIC, glb_bytes, split_glb
from tests.support.paths import REPO_ROOT


def imported_modules(source: str, package: str = "tests") -> set[str]:
    """Every module a source imports, and every `module.name` a `from` import could name (a
    relative import is resolved against `package`)."""
    names: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join(filter(None, [package, base]))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def foreign_test_imports(source: str, package: str = "tests") -> list[str]:
    """The modules under `tests` other than `tests.support` that a source imports."""
    return sorted(name for name in imported_modules(source, package)
                  if name.startswith("tests.") and name != "tests.support"
                  and not name.startswith("tests.support."))


def _sources() -> list[Path]:
    return sorted([*REPO_ROOT.glob("tests/*.py"), *REPO_ROOT.glob("tests/support/*.py"),
                   *REPO_ROOT.glob("benchmarks/*.py")])


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(REPO_ROOT)))
def test_helpers_come_from_the_support_package_only(path: Path) -> None:
    package = ".".join(path.parent.relative_to(REPO_ROOT).parts)
    assert foreign_test_imports(path.read_text(encoding="utf-8"), package) == []


def test_the_import_check_sees_each_way_of_naming_a_test_module() -> None:
    planted = ("from tests.test_security import quad_gltf\nfrom tests import fuzz_cli\n"
               "import tests.conftest\nfrom .gltf_builder import GltfBuilder\n"
               "from tests.support import gltf\nfrom tests.support.meshes import torus\n")
    assert foreign_test_imports(planted) == [
        "tests.conftest", "tests.fuzz_cli", "tests.gltf_builder", "tests.gltf_builder.GltfBuilder",
        "tests.test_security", "tests.test_security.quad_gltf"]


def test_glb_packer_pads_both_chunks_and_the_splitter_returns_them() -> None:
    raw = glb_bytes(b'{"a":1}', b"\x01\x02\x03")
    assert len(raw) % 4 == 0
    assert struct.unpack_from("<III", raw) == (GLB_MAGIC, 2, len(raw))
    assert struct.unpack_from("<II", raw, 12) == (8, CHUNK_JSON)
    assert split_glb(raw) == (b'{"a":1} ', b"\x01\x02\x03\x00")
    assert split_glb(glb_bytes({"a": 1})) == (b'{"a": 1}', None)


def test_glb_packer_can_declare_a_bin_chunk_longer_than_its_data() -> None:
    raw = glb_bytes(b"{}", b"1234", bin_chunk_length=1024)
    assert struct.unpack_from("<II", raw, 24) == (1024, CHUNK_BIN)
    assert len(raw) == 12 + 8 + 4 + 8 + 4
