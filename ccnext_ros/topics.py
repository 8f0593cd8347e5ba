"""Input topic names of depth_node, following the image_transport / image_pipeline conventions of Jazzy.

- The image topic is `<side>/image_rect` after remapping (`-r left/image_rect:=/cam/left/image_raw`).
- The camera_info topic sits beside the *resolved* image topic: `<image namespace>/camera_info`
  (image_transport's getCameraInfoTopic), unless `<side>/camera_info` itself is remapped.
- With parameter `rigs`, each rig's names are under `<rig>/` (`front/left/image_rect`), remappable alike.
- `image_transport: compressed` reads `<resolved image topic>/compressed` (sensor_msgs/CompressedImage);
  camera_info stays beside the base image topic.

Pure functions: the node passes its `resolve_topic_name`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

TRANSPORTS = ("raw", "compressed")
Resolver = Callable[..., str]   # rclpy Node.resolve_topic_name(name, only_expand=False)


def camera_info_beside(image_topic: str) -> str:
    """/cam/left/image_raw -> /cam/left/camera_info; /image -> /camera_info."""
    namespace, slash, _ = image_topic.rpartition("/")
    return f"{namespace}{slash}camera_info"


def transport_topic(image_topic: str, transport: str) -> str:
    """The topic image_transport's `transport` subscriber reads for the base `image_topic`."""
    if transport not in TRANSPORTS:
        raise ValueError(f"image_transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
    return image_topic if transport == "raw" else f"{image_topic}/compressed"


@dataclass(frozen=True)
class InputTopics:
    """Resolved names of one camera's inputs."""

    image: str             # base image topic (remaps applied)
    subscribed_image: str  # what is subscribed: image, or image/compressed
    info: str
    info_remapped: bool    # `<side>/camera_info` was remapped explicitly


def input_topics(resolve: Resolver, side: str, transport: str = "raw", rig: str = "") -> InputTopics:
    """Resolved topics of camera `side` ("left" / "right") for a node whose resolver is `resolve`;
    `rig` (parameter `rigs`) puts them under `<rig>/` (`front/left/image_rect`), relative as well."""
    prefix = f"{rig}/" if rig else ""
    image = resolve(f"{prefix}{side}/image_rect")
    info_name = f"{prefix}{side}/camera_info"
    remapped_info = resolve(info_name)
    info_remapped = remapped_info != resolve(info_name, only_expand=True)
    info = remapped_info if info_remapped else camera_info_beside(image)
    return InputTopics(image, transport_topic(image, transport), info, info_remapped)
