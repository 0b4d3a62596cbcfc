# Source me from the project root after `make setup`:  . ./env.sh
# Gives what a sourced ROS 2 workspace gives, plus the package's executables on PATH
# (on a ROS install you would type `ros2 run virtual_gyro <exe>` instead).
_vg_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")" && pwd)"
source "$_vg_root/.venv/bin/activate"
source "$_vg_root/install/setup.bash"
export PATH="$_vg_root/install/virtual_gyro/lib/virtual_gyro:$PATH"
unset _vg_root
