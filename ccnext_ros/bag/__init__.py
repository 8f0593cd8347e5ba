"""``ccnext-bag``: info, play, record, reindex, process and convert without ``ros2 bag``.

Holds: ``cli`` (the argument parser and ``main``), ``process`` (the node's pipeline over a bag),
``play``, ``record``, ``convert`` (KITTI folders and image pairs -> bags), ``signals`` (SIGINT/SIGTERM
to a clean stop and exit codes), ``fleet`` (many inputs, ``--jobs``, the resumable manifest), ``ranges``
(``--split-seconds``), ``ray_runner`` (``--ray``).

May import: ``ccnext_core`` and the node's ROS-free pieces (``ccnext_ros.params``, ``ccnext_ros.processor``,
``ccnext_ros.conversions``); the nodes never import this package.
"""
