#!/usr/bin/env bash
# Gather, in ignored folders of this checkout, what a machine with an NVIDIA driver and Python 3.12
# but no Vulkan SDK lacks to run the runtime tests and bench_runtime offline:
#   .gl/              the Vulkan loader, GL libraries and the Khronos validation layer (Debian amd64 .debs);
#   build/gpu/wheels  Python 3.12 wheels of the dependencies such a machine usually does not hold;
#   build/spv/        the SPIR-V of runtime/shaders/ (such a machine usually has no glslang);
#   build/gpu/shared  a transient copy of the corpus beside the checkout (`--clean` deletes it; it is
#                     never committed).
# Copy the checkout with those three folders to that machine and run `bash scripts/gpu-run.sh` there.
set -euo pipefail
cd "$(dirname "$0")/.."

if [ "${1:-}" = "--clean" ]; then rm -rf build/gpu; exit 0; fi

PY=${PY:-.venv/bin/python}
mkdir -p .gl build/gpu/wheels build/gpu/shared /tmp/amd64/partial
grep -qx "/.gl/" .git/info/exclude 2>/dev/null || echo "/.gl/" >> .git/info/exclude
o=(-oAPT::Architecture=amd64 -oAPT::Architectures=amd64 -oDir::State::Lists=/tmp/amd64)
apt-get "${o[@]}" update -qq
(cd .gl && apt-get "${o[@]}" download libvulkan1 libegl1 libglvnd0 libopengl0 libgl1 libglx0 \
  libgles2 vulkan-validationlayers)

# click, numpy, scipy, matplotlib and pytest are assumed present beside that machine's Python.
"$PY" -m pip download -q --only-binary=:all: --no-deps --implementation cp --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux_2_28_x86_64 -d build/gpu/wheels \
  vulkan==1.3.275.1 cffi pycparser pygltflib dataclasses-json marshmallow deprecated embreex \
  xatlas

"$PY" -m runtime.rt_pipeline build/spv
rm -rf build/gpu/shared/corpus
if [ -d ../shared/corpus ]; then cp -r ../shared/corpus build/gpu/shared/; fi
du -sh .gl build/gpu build/spv
