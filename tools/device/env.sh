# Source on the GPU machine (repo root) after the .device parts were staged (shared/device/README.md):
# puts the staged packages and the repo on PYTHONPATH and points the robot loader at the carried
# Panda description (.device/share). numpy, scipy, tqdm and matplotlib are already on that machine.
set -e
bash .device/stage.sh >/dev/null
source /tmp/idf-device/env.sh
export PYTHONPATH=$PWD:$PYTHONPATH
export IDF_ROBOT_SHARE=$PWD/.device/share
# Kernels compiled ahead of time here (tools/device/aot.py): Warp loads them instead of compiling.
export WARP_CACHE_PATH=/tmp/idf-warp-cache IDF_WARP_CUDA_OUTPUT=cubin
if [ -f .device/warp-cache.tar.xz ] && [ ! -f "$WARP_CACHE_PATH/.unpacked" ]; then
    mkdir -p "$WARP_CACHE_PATH" && tar xJf .device/warp-cache.tar.xz -C "$WARP_CACHE_PATH" && touch "$WARP_CACHE_PATH/.unpacked"
fi
set +e
