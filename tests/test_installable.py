"""The runtime works where it is installed, not only in this checkout.

* SPIR-V lookup (`runtime.spirv`): $HIMALAYA_SPV_DIR, then the SPIR-V a wheel carries, then
  build/spv, then the user cache; a stale name is never served; with no SPIR-V and no glslang the
  error is coded (E_SHADER_NO_SPIRV) and names the fixes; unreadable sources are E_SHADER_SOURCES.
* The wheel (slow): built offline from a copy of the packaged sources with glslang present, it
  carries the GLSL and its SPIR-V under the sources' hash; installed into a fresh virtual
  environment outside the checkout (its dependencies are the outer environment's, through a .pth
  file, so nothing is downloaded), it cooks and renders with no glslangValidator on PATH, importing
  the runtime from the installed wheel. A wheel built without glslang renders nothing and says
  why: `render` exits 1 with E_SHADER_NO_SPIRV and no traceback.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

from runtime import spirv
from tests.support.devices import lavapipe_or_skip
from tests.support.gltf import write_quad
from tests.support.paths import REPO_ROOT

PACKAGED = ("pyproject.toml", "setup.py", "README.md", "cooker", "runtime")
"""What a wheel is built from (pyproject.toml names README.md as the long description)."""
TIMEOUT_S = 180


# --- lookup, in process ---------------------------------------------------------------------

@pytest.fixture
def dirs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> dict[str, Path]:
    """Every folder of the lookup redirected under tmp_path, each empty."""
    named = {k: tmp_path / k for k in ("env", "packaged", "checkout", "xdg")}
    for d in named.values():
        d.mkdir()
    monkeypatch.setenv(spirv.ENV_SPV_DIR, str(named["env"]))
    monkeypatch.setattr(spirv, "PACKAGED_SPV_DIR", named["packaged"])
    monkeypatch.setattr(spirv, "source_tree_root", lambda: named["checkout"])
    monkeypatch.setenv("XDG_CACHE_HOME", str(named["xdg"]))
    return named


def _plant(folder: Path, stage: str, digest: str, payload: bytes) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / spirv.spv_name(stage, digest)).write_bytes(payload)


def _no_glslang(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    empty = tmp_path / "empty-path"
    empty.mkdir(exist_ok=True)
    monkeypatch.setenv("PATH", str(empty))


def test_spirv_is_looked_up_env_then_package_then_checkout_then_user_cache(
        dirs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _no_glslang(monkeypatch, tmp_path)  # a lookup that fell through would fail to compile
    digest = spirv.source_hash()
    stage = spirv.STAGES[0]
    places = [("env", dirs["env"]), ("packaged", dirs["packaged"]),
              ("checkout", dirs["checkout"] / "build" / "spv"),
              ("xdg", dirs["xdg"] / "himalaya" / "spv")]
    for name, folder in places:
        _plant(folder, stage, digest, name.encode())
    for name, folder in places:  # remove the winner each round: the next one serves
        assert spirv.spirv(stage) == name.encode()
        (folder / spirv.spv_name(stage, digest)).unlink()


def test_spirv_of_other_sources_is_never_served(
        dirs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _no_glslang(monkeypatch, tmp_path)
    stale = "0" * 16
    assert stale != spirv.source_hash()
    for folder in dirs.values():
        _plant(folder, spirv.STAGES[0], stale, b"stale")
    with pytest.raises(spirv.ShaderBuildError) as err:
        spirv.spirv(spirv.STAGES[0])
    assert err.value.code == spirv.NO_SPIRV


def test_no_spirv_and_no_glslang_is_a_coded_error_naming_the_fixes(
        dirs: dict[str, Path], monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    _no_glslang(monkeypatch, tmp_path)
    with pytest.raises(spirv.ShaderBuildError) as err:
        spirv.spirv("trace.rchit")
    exc = err.value
    assert exc.code == spirv.NO_SPIRV == "E_SHADER_NO_SPIRV"
    for fix in ("glslang-tools", spirv.ENV_SPV_DIR, "python -m runtime.rt_pipeline",
                str(dirs["env"]), spirv.source_hash()):
        assert fix in str(exc)


def test_missing_shader_sources_are_a_coded_error(tmp_path: Path) -> None:
    shutil.copytree(spirv.SHADER_DIR, tmp_path / "shaders")
    (tmp_path / "shaders" / "common.glsl").unlink()
    with pytest.raises(spirv.ShaderBuildError) as err:
        spirv.source_hash(tmp_path / "shaders")
    assert err.value.code == spirv.SOURCES and "common.glsl" in err.value.reason


@pytest.mark.skipif(shutil.which(spirv.GLSLANG) is None, reason="needs glslangValidator")
def test_missing_spirv_is_compiled_into_the_env_folder_under_the_sources_hash(
        dirs: dict[str, Path]) -> None:
    code = spirv.spirv("trace.rmiss")
    assert code[:4] == b"\x03\x02\x23\x07"  # the SPIR-V magic, little-endian
    assert sorted(p.name for p in dirs["env"].iterdir()) == sorted(
        spirv.spv_name(s, spirv.source_hash()) for s in spirv.STAGES)


def test_rt_pipeline_cli_without_glslang_exits_1_with_the_code(tmp_path: Path) -> None:
    env = {**os.environ, "PATH": str(tmp_path)}
    proc = subprocess.run([sys.executable, "-m", "runtime.spirv", str(tmp_path / "out")],
                          cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1 and spirv.NO_SPIRV in proc.stderr
    assert "Traceback" not in proc.stderr


# --- the wheel, installed -------------------------------------------------------------------

def _build_wheel(tmp: Path, name: str, path_env: str) -> Path:
    """A wheel of a copy of the packaged sources (the checkout's build/ and egg-info untouched:
    other runs may use them), built offline with this interpreter's setuptools and wheel."""
    src = tmp / f"src-{name}"
    src.mkdir()
    for entry in PACKAGED:
        item = REPO_ROOT / entry
        if item.is_dir():
            shutil.copytree(item, src / entry,
                            ignore=shutil.ignore_patterns("__pycache__", "*.pyc", "spv"))
        else:
            shutil.copy2(item, src / entry)
    dist = tmp / f"dist-{name}"
    proc = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps",
                           "--no-build-isolation", "--no-index", "-w", str(dist), str(src)],
                          env={**os.environ, "PATH": path_env}, cwd=tmp, capture_output=True,
                          text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    (wheel,) = dist.glob("himalaya_cooker-*.whl")
    return wheel


def _install(tmp: Path, name: str, wheel: Path) -> Path:
    """A fresh virtual environment holding the wheel; the dependencies come from this one."""
    venv = tmp / f"venv-{name}"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True,
                   timeout=TIMEOUT_S)
    python = venv / "bin" / "python"
    proc = subprocess.run([sys.executable, "-m", "pip", "--python", str(python), "install",
                           "--no-deps", "--no-index", "-q", str(wheel)], capture_output=True,
                          text=True, timeout=TIMEOUT_S)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()"
                           "['purelib'])"], capture_output=True, text=True, check=True,
                          cwd=tmp).stdout.strip()
    # Lines of a .pth are appended to sys.path after the venv's own site-packages, and .pth
    # files inside them are not run: the outer editable install of this checkout stays inert.
    Path(site, "outer_dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n",
                                                    encoding="utf-8")
    return venv


def _run(venv: Path, tmp: Path, *args: str, **env: str) -> subprocess.CompletedProcess[str]:
    """A program of the installed venv, from a folder outside the checkout, with no glslang on
    PATH and an empty home (no user cache to fall back on)."""
    home = tmp / "home"
    home.mkdir(exist_ok=True)
    empty = tmp / "empty-path"
    empty.mkdir(exist_ok=True)
    clean = {k: v for k, v in os.environ.items()
             if k not in ("PYTHONPATH", spirv.ENV_SPV_DIR, "VIRTUAL_ENV")}
    clean.update(PATH=str(empty), HOME=str(home), XDG_CACHE_HOME=str(home / ".cache"), **env)
    return subprocess.run([str(venv / "bin" / args[0]), *args[1:]], cwd=tmp, env=clean,
                          capture_output=True, text=True, timeout=TIMEOUT_S,
                          stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def lavapipe() -> None:
    lavapipe_or_skip()


@pytest.fixture(scope="module")
def outside(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder outside the checkout, for wheels, venvs and scenes."""
    tmp = tmp_path_factory.mktemp("installed")
    assert REPO_ROOT not in tmp.parents
    return tmp


@pytest.mark.slow
@pytest.mark.skipif(shutil.which(spirv.GLSLANG) is None, reason="needs glslangValidator")
def test_the_installed_wheel_cooks_and_renders_without_glslang(lavapipe: None,
                                                               outside: Path) -> None:
    wheel = _build_wheel(outside, "spirv", os.environ.get("PATH", ""))
    names = set(zipfile.ZipFile(wheel).namelist())
    digest = spirv.source_hash()
    assert {f"runtime/shaders/{n}" for n in (*spirv.STAGES, *spirv.INCLUDES)} <= names
    assert {f"runtime/spv/{spirv.spv_name(s, digest)}" for s in spirv.STAGES} <= names
    venv = _install(outside, "spirv", wheel)

    where = _run(venv, outside, "python", "-c", "import runtime; print(runtime.__file__)")
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(venv)

    gltf = write_quad(outside / "scene", n=4)
    cooked = outside / "scene" / "quad.hscene"
    cook = _run(venv, outside, "himalaya-cook", "cook", str(gltf), "-o", str(cooked), "-q")
    assert cook.returncode == 0, cook.stderr
    png = outside / "scene" / "quad.png"
    render = _run(venv, outside, "himalaya-cook", "render", str(cooked), "-o", str(png),
                  "--device", "lavapipe", "--width", "64", "--height", "48")
    assert render.returncode == 0, render.stdout + render.stderr
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert " 0.0% of pixels hit" not in render.stdout
    assert not list((outside / "home").rglob("*.spv")), "compiled although the wheel has SPIR-V"


@pytest.mark.slow
def test_a_wheel_built_without_glslang_says_what_to_install(lavapipe: None, outside: Path
                                                            ) -> None:
    wheel = _build_wheel(outside, "bare", str(outside / "empty-path"))
    assert not [n for n in zipfile.ZipFile(wheel).namelist() if n.endswith(".spv")]
    venv = _install(outside, "bare", wheel)
    gltf = write_quad(outside / "bare-scene")
    cooked = outside / "bare-scene" / "quad.hscene"
    assert _run(venv, outside, "himalaya-cook", "cook", str(gltf), "-o", str(cooked),
                "-q").returncode == 0
    empty_spv = outside / "no-spirv"
    empty_spv.mkdir()
    render = _run(venv, outside, "himalaya-cook", "render", str(cooked), "-o",
                  str(outside / "bare.png"), "--device", "lavapipe", "--width", "8",
                  "--height", "8", HIMALAYA_SPV_DIR=str(empty_spv))
    assert render.returncode == 1, render.stdout + render.stderr
    assert spirv.NO_SPIRV in render.stderr and "glslang-tools" in render.stderr
    assert "Traceback" not in render.stderr
    assert not (outside / "bare.png").exists()
