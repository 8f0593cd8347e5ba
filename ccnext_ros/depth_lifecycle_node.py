"""depth_lifecycle_node: the depth node as a managed (lifecycle) node, for Nav2-style bring-up.

Same parameters, topics, processing and shutdown as depth_node (it *is* DepthNode, run through
the ROS 2 lifecycle instead of starting at once):

    unconfigured --configure--> inactive   parameters read and checked, backend built (weights
                                           loaded); an error fails the transition, logged as one
                                           `configure failed: ...` line, and the node stays
                                           unconfigured (e.g. put the weights file in place and
                                           configure again)
    inactive --activate--> active          publishers, subscriptions, worker, status, /diagnostics;
                                           fails (`activate failed: ...`, still inactive) while an
                                           in-process backend is stuck in a pair from before
    active --deactivate--> inactive        all of that closed: no work, no subscriptions (a pair
                                           still computing after 10 s: a child backend is killed,
                                           an in-process one's result dropped)
    inactive --cleanup--> unconfigured     backend released, its memory given back (ccnext runs
                                           in a child process by default, backend_process auto,
                                           which cleanup ends)

Every parameter can be set while unconfigured (weights, backend, sizes, QoS: read at the next
configure); once configured only the live ones can, as in depth_node. A transition requested
by id that the current state does not have gets a failed reply and a warning (rclpy 7.1 would
raise in the service callback and end the process: rclpy issue #1209).
    any --shutdown--> finalized            deactivated and released as needed

Drive it with the lifecycle services (`ros2 lifecycle set /depth_lifecycle_node configure`,
Nav2's lifecycle_manager): <node>/change_state, <node>/get_state. The process keeps running in
`finalized` until it is stopped (SIGINT / SIGTERM), as rclcpp lifecycle nodes do.

Run: `ros2 run ccnext_ros depth_lifecycle_node --ros-args --params-file config/kitti.yaml`.
"""

from __future__ import annotations

if __name__ == "__main__":   # python -m: a Ctrl-C during the imports below ends quietly
    from ccnext_ros.interrupt import quiet_until_started

    quiet_until_started()

import sys
from typing import Any

from lifecycle_msgs.srv import ChangeState
from rclpy.lifecycle import LifecycleNode, LifecycleState, TransitionCallbackReturn

from ccnext_core.errors import CCNeXtError
from ccnext_core.runtime.isolated import BackendStalledError

from .depth_node import DepthNode, run_node
from .params import ParameterError, declare_parameters


class DepthLifecycleNode(DepthNode, LifecycleNode):
    """DepthNode whose configure / activate / deactivate / cleanup steps are lifecycle transitions.

    `last_error` holds the one-line cause of the last failed configure ("" when none).
    """

    _starts_active = False
    _backend_in_child_by_default = True   # cleanup must give the backend's memory back
    _fixed_parameters_when = "while unconfigured (cleanup, set, configure)"

    def __init__(self, node_name: str = "depth_lifecycle_node", backend: Any = None, **kwargs: Any) -> None:
        super().__init__(node_name, backend, **kwargs)
        self.last_error = ""
        self._active = False
        self._guard_change_state()
        try:  # declared now, so that they can be set before the first configure
            declare_parameters(self, configure_time_writable=True)
        except ParameterError as err:  # configure reports it (and fails) again
            self.last_error = str(err).splitlines()[0]

    def _guard_change_state(self) -> None:
        """Answer a transition id the current state does not have with success False."""
        service = getattr(self, "_service_change_state", None)
        if service is None:  # no communication interface
            return
        handle = service.callback

        def change_state(request: ChangeState.Request,
                         response: ChangeState.Response) -> ChangeState.Response:
            transition = request.transition
            if not transition.label:
                available = {t[0]: t[1] for t in self._state_machine.available_transitions}
                if transition.id not in available:
                    state = self._state_machine.current_state[1]
                    self.get_logger().warning(
                        f"transition id {transition.id} refused: state {state} has only "
                        + ", ".join(f"{label} ({tid})" for tid, label in sorted(available.items())))
                    response.success = False
                    return response
            return handle(request, response)

        service.callback = change_state

    def on_configure(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.configure_pipeline()
        except (ParameterError, CCNeXtError) as err:
            self.last_error = str(err).splitlines()[0]
            self.get_logger().error(f"configure failed: {self.last_error}")
            self.release_pipeline()
            return TransitionCallbackReturn.FAILURE
        self.last_error = ""
        self.get_logger().info(f"configured: backend {self.processor.backend.name}")
        return super().on_configure(state)

    def on_activate(self, state: LifecycleState) -> TransitionCallbackReturn:
        try:
            self.activate_pipeline()
        except BackendStalledError as err:   # nothing was opened: still inactive, and it says why
            self.get_logger().error(f"activate failed: {err}")
            return TransitionCallbackReturn.FAILURE
        self._active = True
        return super().on_activate(state)

    def on_deactivate(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.get_logger().info("deactivated: no subscriptions, no work")
        return super().on_deactivate(state)

    def on_cleanup(self, state: LifecycleState) -> TransitionCallbackReturn:
        self.release_pipeline()
        self.get_logger().info("cleaned up: backend released")
        return super().on_cleanup(state)

    def on_shutdown(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.release_pipeline()
        return super().on_shutdown(state)

    def on_error(self, state: LifecycleState) -> TransitionCallbackReturn:
        self._deactivate()
        self.release_pipeline()
        return TransitionCallbackReturn.SUCCESS   # back to unconfigured

    def _deactivate(self) -> None:
        if self._active:
            self.deactivate_pipeline()
            self._active = False

    def destroy_node(self) -> None:
        self._closing = True   # the pair in progress is not waited for long (SIGINT ends within seconds)
        self._deactivate()
        # The state machine holds the node's handle: destroyed with its services (in
        # super().destroy_node), it lets the node go, and with it the node's /rosout entry, so that
        # the totals line after it does not try a publisher a SIGINT has invalidated.
        self._state_machine.destroy_when_not_in_use()
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Entry point of `ros2 run ccnext_ros depth_lifecycle_node`; returns the exit code."""
    return run_node(DepthLifecycleNode, args)


if __name__ == "__main__":
    sys.exit(main())
