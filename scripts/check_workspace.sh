#!/usr/bin/env bash
# Prove the README's workspace build with a real colcon, on a machine without an apt ROS:
# a scratch workspace WS gets a copy of this repository as src/osp, a scratch venv gets colcon,
# catkin_pkg and rosdep from PyPI and sees the project venv's packages (the ROS 2 Jazzy wheels,
# tf2_msgs, torch) through a .pth file, and then the README's commands run in WS:
#
#   rosdep keys are checked (the key database cannot be downloaded here: `rosdep check` is not
#   run; tests/test_packaging.py checks the keys), colcon build with the README's
#   --base-paths, source install/setup.bash, and the installed occupancy_node starts and exits
#   on SIGTERM with status 0.
#
#   bash scripts/check_workspace.sh [VENV=.venv] [WS=/tmp/osp_ws]
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=$(cd "${1:-$HERE/.venv}" && pwd)
WS=${2:-/tmp/osp_ws}
TOOLS=$WS/.colcon_venv
SITE=$("$VENV/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')

rm -rf "$WS/src" "$WS/build" "$WS/install" "$WS/log"
mkdir -p "$WS/src/osp"
# What a clone has: the tracked and untracked-but-not-ignored files.
(cd "$HERE" && git ls-files -co --exclude-standard -z | xargs -0 cp --parents -t "$WS/src/osp")
if [[ ! -x $TOOLS/bin/colcon ]]; then
  python3 -m venv "$TOOLS"
  "$TOOLS/bin/python" -m pip install --disable-pip-version-check -q colcon-common-extensions catkin_pkg rosdep \
    2> >(grep -v "^WARNING: Location '.*' is ignored" >&2)
fi
echo "$SITE" > "$("$TOOLS/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/osp_venv.pth"

# The venv root is the ROS prefix of the wheels (what /opt/ros/jazzy is for an apt install);
# its libraries are found through LD_LIBRARY_PATH, as an apt install's setup.bash sets it (the
# wheels' bootstrapper does that for the venv's own python only).
LD_LIBRARY_PATH=$("$VENV/bin/python" -c 'import ros_wheels_bootstrapper as b; print(b.get_ros_paths())')
export LD_LIBRARY_PATH _ROS_WHEELS_BOOTSTRAP_COMPLETE=1
export AMENT_PREFIX_PATH=$VENV CMAKE_PREFIX_PATH=$VENV PATH=$TOOLS/bin:$VENV/bin:$PATH
unset PYTHONPATH
cd "$WS"
"$TOOLS/bin/python" - <<'EOF'
from catkin_pkg.packages import find_packages
found = {}
for base in ("src", "src/osp/osp_interfaces"):
    found.update({p.name: f"{base}/{rel}" for rel, p in find_packages(base).items()})
print("rosdep --from-paths finds:", found)
assert set(found) == {"osp_ros", "osp_interfaces"}, found
EOF
t0=$SECONDS
colcon build --base-paths src src/osp/osp_interfaces --event-handlers console_direct- \
  --cmake-args -DPython3_EXECUTABLE="$VENV/bin/python3" -DBUILD_TESTING=OFF
echo "colcon build: $((SECONDS - t0)) s"
set +u
# shellcheck disable=SC1091
source install/setup.bash
set -u
test -x install/osp_ros/lib/osp_ros/occupancy_node
python3 -c 'import osp_interfaces.srv, osp_ros, sys; print("imports from", osp_ros.__file__)'
log=$WS/node.log
ROS_DOMAIN_ID=${ROS_DOMAIN_ID:-91} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST \
  install/osp_ros/lib/osp_ros/occupancy_node --ros-args -p model.threads:=1 > "$log" 2>&1 &
pid=$!
for _ in $(seq 1 120); do grep -q "ready:" "$log" && break; sleep 1; done
kill -TERM "$pid" 2>/dev/null || true
wait "$pid" && rc=0 || rc=$?
cat "$log"
grep -q "ready:" "$log" || { echo "check_workspace: the node never got ready" >&2; exit 1; }
[[ $rc == 0 ]] || { echo "check_workspace: the node exited with $rc" >&2; exit 1; }
echo "check_workspace: ok (colcon build, source, occupancy_node from the install)"
