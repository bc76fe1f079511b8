# Source on the GPU machine (repo root) after the .device parts were staged (shared/device/README.md):
# puts the staged packages and the repo on PYTHONPATH and points the robot loader at the carried
# Panda description (.device/share). numpy, scipy, tqdm and matplotlib are already on that machine.
set -e
bash .device/stage.sh >/dev/null
source /tmp/idf-device/env.sh
export PYTHONPATH=$PWD:$PYTHONPATH
export IDF_ROBOT_SHARE=$PWD/.device/share
set +e
