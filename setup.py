"""Build step of the wheel: it carries the SPIR-V of the shaders it packs, when glslang is here.

Everything else is declared in pyproject.toml. `build_py` copies the packages (the GLSL in
`runtime/shaders/` is package data), then compiles those copied sources with
`runtime.spirv.compile_all` into `runtime/spv/` of the build tree, named by their hash as the
runtime looks them up, so the wheel's SPIR-V is that of the GLSL beside it. Without
glslangValidator on PATH the wheel is built without SPIR-V, with a warning; the installed
runtime then compiles on first use, or says with E_SHADER_NO_SPIRV what to install. An editable
install compiles nothing: a checkout compiles into build/spv on use.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py

ROOT = Path(__file__).resolve().parent


class BuildPyWithSpirv(build_py):
    """`build_py`, then the SPIR-V of the copied shaders beside them."""

    def run(self) -> None:
        super().run()
        if getattr(self, "editable_mode", False):
            return
        sys.path.insert(0, str(ROOT))  # this tree's runtime, whatever else is installed
        try:
            from runtime import spirv
        finally:
            sys.path.remove(str(ROOT))
        if shutil.which(spirv.GLSLANG) is None:
            self.warn(f"{spirv.GLSLANG} not on PATH: this wheel carries no SPIR-V; where it is "
                      f"installed, the runtime needs glslang or ${spirv.ENV_SPV_DIR}")
            return
        package = Path(self.build_lib) / "runtime"
        shutil.rmtree(package / spirv.PACKAGED_SPV_DIR.name, ignore_errors=True)  # no stale one
        for path in spirv.compile_all(package / spirv.PACKAGED_SPV_DIR.name,
                                      shader_dir=package / spirv.SHADER_DIR.name):
            self.announce(f"compiled {path}", level=2)


setup(cmdclass={"build_py": BuildPyWithSpirv})
