# Source on the GPU machine (repo root) after the .device parts were staged (shared/device/README.md):
# puts the staged packages, the extra wheels and the repo on PYTHONPATH and points the robot loader
# at the carried Panda description.
set -e
bash .device/stage.sh >/dev/null
source /tmp/idf-device/env.sh
if [ -d .device/extra ] && [ ! -f /tmp/idf-device/extra/.done ]; then
  python3 -m pip install -q --no-index --no-deps --no-compile --target /tmp/idf-device/extra .device/extra/*.whl
  touch /tmp/idf-device/extra/.done
fi
export PYTHONPATH=$PWD:$PYTHONPATH:/tmp/idf-device/extra
export IDF_ROBOT_SHARE=$PWD/.device/share
[ -d "$IDF_ROBOT_SHARE" ] || export IDF_ROBOT_SHARE=/tmp/idf-device/share
mkdir -p /tmp/idf-device/share && cp -rn .device/share/* /tmp/idf-device/share/ 2>/dev/null || true
set +e
