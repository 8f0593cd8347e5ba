# Source this before starting anything that creates an rclpy context: DDS traffic stays on
# this machine (loopback + shared memory) and on this project's own domain.
_ccnext_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export FASTDDS_DEFAULT_PROFILES_FILE="$_ccnext_root/config/fastdds_localhost.xml"
# Fast DDS 2.14 (Jazzy) reads only the older name; both point at the same profile.
export FASTRTPS_DEFAULT_PROFILES_FILE="$FASTDDS_DEFAULT_PROFILES_FILE"
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_DOMAIN_ID="${CCNEXT_ROS_DOMAIN_ID:-57}"
if [ -d "$_ccnext_root/.venv" ]; then
    export AMENT_PREFIX_PATH="$_ccnext_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
    # the tools (ccnext-bag, ccnext-eval, ...) as the README and docs call them, without activating the venv
    case ":$PATH:" in
        *":$_ccnext_root/.venv/bin:"*) ;;
        *) export PATH="$_ccnext_root/.venv/bin${PATH:+:$PATH}" ;;
    esac
fi
unset _ccnext_root
