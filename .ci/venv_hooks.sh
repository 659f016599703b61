#!/usr/bin/env bash
# Make the virtual environment a self-contained ROS 2 prefix.
#   venv_hooks.sh VENV            after the pip install: environment lines in bin/activate
#   venv_hooks.sh VENV BUILD      after colcon: the workspace packages on sys.path and the
#                                 `mpc-privacy` command on PATH
set -euo pipefail
venv=$(cd "$1" && pwd)
activate="$venv/bin/activate"
marker="# >>> mpc-privacy ROS prefix >>>"
if ! grep -qF "$marker" "$activate"; then
  cat >> "$activate" <<ACT
$marker
# The venv is a ROS 2 Jazzy install prefix (like /opt/ros/jazzy): ament index, CMake packages, libs.
export AMENT_PREFIX_PATH="\$VIRTUAL_ENV\${AMENT_PREFIX_PATH:+:\$AMENT_PREFIX_PATH}"
export CMAKE_PREFIX_PATH="\$VIRTUAL_ENV\${CMAKE_PREFIX_PATH:+:\$CMAKE_PREFIX_PATH}"
export LD_LIBRARY_PATH="\$VIRTUAL_ENV/lib\${LD_LIBRARY_PATH:+:\$LD_LIBRARY_PATH}"
# Network rule: DDS discovery stays on loopback unless you export another range yourself.
export ROS_AUTOMATIC_DISCOVERY_RANGE="\${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
# <<< mpc-privacy ROS prefix <<<
ACT
fi
site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
# Any interpreter of the venv (also one started without `activate`, e.g. by `ros2 run`-style
# wrappers or subprocesses) finds the ament index of its own prefix.
cat > "$site/mpc_privacy_prefix.pth" <<'PTH'
import os, sys; _p = os.environ.get("AMENT_PREFIX_PATH", ""); sys.prefix in _p.split(os.pathsep) or os.environ.__setitem__("AMENT_PREFIX_PATH", sys.prefix + (os.pathsep + _p if _p else ""))
PTH
if [ $# -ge 2 ]; then
  build=$(cd "$2" && pwd)
  : > "$site/mpc_privacy_workspace.pth"
  for pkg in mpc_privacy_cloud mpc_privacy_plant mpc_privacy_attack; do
    echo "$build/$pkg" >> "$site/mpc_privacy_workspace.pth"
  done
  ln -sf "../lib/mpc_privacy_attack/mpc-privacy" "$venv/bin/mpc-privacy"
fi
