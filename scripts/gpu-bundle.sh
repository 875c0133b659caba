#!/usr/bin/env bash
# Prepare what the NVIDIA device machine lacks, in ignored folders of this checkout, so that the
# device tool can carry it: the Vulkan loader and validation layer (.gl/, Debian amd64 .debs),
# Python 3.12 wheels of the dependencies its image does not hold (build/gpu/wheels), SPIR-V
# compiled here (build/spv; it has no glslang), and a transient copy of ../shared/corpus
# (build/gpu/shared, deleted by `scripts/gpu-bundle.sh --clean`; never committed).
#
# Then call the device tool's run with carry [".gl", "build/gpu", "build/spv"] and the command
# `bash scripts/gpu-run.sh` (runtime tests on the GPU with the validation layer, then
# bench_runtime into $OUT/bench).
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

"$PY" -m pip download -q --only-binary=:all: --no-deps --implementation cp --python-version 3.12 \
  --platform manylinux2014_x86_64 --platform manylinux_2_17_x86_64 \
  --platform manylinux_2_28_x86_64 -d build/gpu/wheels \
  vulkan==1.3.275.1 cffi pycparser pygltflib dataclasses-json marshmallow deprecated embreex \
  xatlas  # click, numpy, scipy, matplotlib, pytest: already in the device image

"$PY" -m runtime.rt_pipeline build/spv
rm -rf build/gpu/shared/corpus
cp -r ../shared/corpus build/gpu/shared/
du -sh .gl build/gpu build/spv
