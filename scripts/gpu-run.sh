#!/usr/bin/env bash
# On a machine with an NVIDIA driver and no Vulkan SDK, over what scripts/gpu-bundle.sh gathered:
# unpack the Vulkan loader and GL libraries (into /) and the validation layer (into /tmp), install
# the wheels beside the machine's Python, then run the runtime tests on the GPU with validation
# on, and bench_runtime into $OUT/bench (build/bench-gpu/bench when OUT is unset).
set -uo pipefail
cd "$(dirname "$0")/.."
for f in .gl/lib*.deb; do dpkg -x "$f" /; done; ldconfig
mkdir -p /tmp/vvl && dpkg -x .gl/vulkan-validationlayers_*.deb /tmp/vvl
export VK_LAYER_PATH=/tmp/vvl/usr/share/vulkan/explicit_layer.d
export LD_LIBRARY_PATH=/tmp/vvl/usr/lib/x86_64-linux-gnu
# Container images of the NVIDIA driver keep its ICD manifest here rather than in /usr/share.
icd=/usr/local/nvidia/share/vulkan/icd.d/nvidia_icd.json
if [ -f "$icd" ]; then export VK_DRIVER_FILES="$icd"; fi
[ -d /tmp/pylib ] || python3 -m pip install -q --no-index --no-deps --target /tmp/pylib \
  build/gpu/wheels/*.whl
[ -e ../shared ] || ln -s "$PWD/build/gpu/shared" ../shared
export PYTHONPATH="/tmp/pylib:$PWD" HIMALAYA_DEVICE=gpu HIMALAYA_SPV_DIR="$PWD/build/spv"
nvidia-smi --query-gpu=name,driver_version --format=csv,noheader
python3 -m pytest -q -p no:cacheprovider tests/test_runtime_vulkan.py
rc=$?
python3 -m benchmarks.run --only runtime --out "${OUT:-build/bench-gpu}/bench"
exit $rc
