"""Console entry points of the two nodes (`ccnext-depth-node`, `ccnext-depth-lifecycle-node`): a Ctrl-C
while the node still imports ends it quietly (ccnext_ros.interrupt), then the node's own main runs."""

from __future__ import annotations

from ccnext_ros.interrupt import quiet_until_started


def depth_node() -> int:
    """`ccnext-depth-node`."""
    quiet_until_started()
    from ccnext_ros.depth_node import main

    return main()


def depth_lifecycle_node() -> int:
    """`ccnext-depth-lifecycle-node`."""
    quiet_until_started()
    from ccnext_ros.depth_lifecycle_node import main

    return main()
