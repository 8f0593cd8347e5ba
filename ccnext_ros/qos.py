"""Input QoS of depth_node: which reliability each image / camera_info subscription takes.

`image_qos_reliability`:
- `auto` (default): follow the topic's publishers. Reliable when every publisher offers reliable
  (a best-effort subscription would downgrade a reliable publisher to best-effort delivery, and
  large images then get lost on the way), best effort as soon as one offers best effort (a
  reliable subscription would not match it). With no publisher the current choice stays.
- `best_effort` / `reliable`: fixed.
An explicit `qos_overrides./<topic>.subscription.reliability` parameter (the ROS 2 QoS override
convention, as in Jazzy's stereo_image_proc) wins over both.

Pure functions on the policy names "reliable" / "best_effort"; the node polls the graph, calls
`AutoReliability.update` and re-creates a subscription when it returns a change, make-before-break
(`SubscriptionHandover`: the old subscription stays until the new one is seen to overlap it).
"""

from __future__ import annotations

import collections
import difflib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

AUTO, BEST_EFFORT, RELIABLE = "auto", "best_effort", "reliable"
RELIABILITY_CHOICES = (AUTO, BEST_EFFORT, RELIABLE)
# Policies a subscription of the node takes from the qos_overrides parameters.
OVERRIDABLE_POLICIES = ("history", "depth", "reliability")
_POLICY_VALUES = {"history": ("keep_last", "keep_all", "system_default"),
                  "reliability": (AUTO, RELIABLE, BEST_EFFORT, "system_default")}


def override_name(topic: str, policy: str) -> str:
    """The ROS 2 QoS override parameter of a subscription: qos_overrides.<topic>.subscription.<policy>.

    `topic` is the fully resolved topic name (remaps applied), as rclpy declares it.
    """
    return f"qos_overrides.{topic}.subscription.{policy}"


def explicit_override(overrides: Mapping[str, Any], topic: str, policy: str) -> Any:
    """The value the user gave for `policy` of `topic` (params file or -p), or None."""
    return overrides.get(override_name(topic, policy))


def override_problems(overrides: Mapping[str, Any], topics: Iterable[str]) -> list[str]:
    """What is wrong with the `qos_overrides.*` entries the user gave, for a node subscribing `topics`.

    One line per bad entry: a topic the node does not subscribe (with the closest one it does),
    a publisher entry (outputs take no overrides), a policy other than history / depth /
    reliability, or a value rclpy would refuse with a C-level dump (depth < 1, unknown names).
    """
    topics = sorted(set(topics))
    problems = []
    for name, value in sorted(overrides.items()):
        if not name.startswith("qos_overrides."):
            continue
        parts = name.removeprefix("qos_overrides.").split(".")
        if len(parts) != 3:
            problems.append(f"{name}: not of the form qos_overrides.<topic>.subscription.<policy>")
            continue
        topic, entity, policy = parts
        if topic not in topics:
            closest = difflib.get_close_matches(topic, topics, n=1, cutoff=0.0)
            hint = f"did you mean {closest[0]}? " if closest else ""
            problems.append(f"{name}: the node subscribes no topic {topic} ({hint}it subscribes "
                            f"{', '.join(topics)})")
        elif entity != "subscription":
            problems.append(f"{name}: only subscriptions take qos_overrides (the outputs' QoS is fixed)")
        elif policy not in OVERRIDABLE_POLICIES:
            problems.append(f"{name}: the node takes {', '.join(OVERRIDABLE_POLICIES)} overrides, "
                            f"not {policy}")
        elif policy == "depth" and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            problems.append(f"qos_overrides.{topic}.subscription: depth = {value!r} must be an integer >= 1")
        elif policy in _POLICY_VALUES and str(value).lower() not in _POLICY_VALUES[policy]:
            problems.append(f"qos_overrides.{topic}.subscription: {policy} = {value!r} is not one of "
                            f"{', '.join(_POLICY_VALUES[policy])}")
    return problems


def policy_name(policy: Any) -> str:
    """rclpy ReliabilityPolicy (or its name) -> "reliable" / "best_effort" / "system_default" / "unknown"."""
    return str(getattr(policy, "name", policy)).lower()


def offered_reliability(offered: Iterable[str]) -> str | None:
    """What publishers together offer: "reliable" if all do, "best_effort" if any does not, None if none."""
    names = [policy_name(p) for p in offered]
    if not names:
        return None
    return RELIABLE if all(name == RELIABLE for name in names) else BEST_EFFORT


def initial_reliability(mode: str, override: str | None = None) -> str:
    """Reliability of a subscription at creation: the override, the fixed mode, or best effort for auto.

    auto starts best effort because that matches any publisher, so data flows before the graph
    is known; the first poll switches to reliable if the publishers offer it.
    """
    if override is not None:
        return policy_name(override)
    if mode not in RELIABILITY_CHOICES:
        raise ValueError(f"reliability mode must be one of {', '.join(RELIABILITY_CHOICES)}, got {mode!r}")
    return BEST_EFFORT if mode == AUTO else mode


@dataclass(frozen=True)
class ReliabilityChange:
    """A decision to re-create one subscription with another reliability."""

    topic: str
    old: str
    new: str
    publishers: int

    def describe(self) -> str:
        offer = RELIABLE if self.new == RELIABLE else "best effort (at least one)"
        return (f"{self.topic}: {self.publishers} publisher(s) offer {offer}; "
                f"subscription reliability {self.old} -> {self.new} (image_qos_reliability auto)")


class AutoReliability:
    """Tracks the reliability of one auto subscription; `update` with its publishers' offers.

    `current` is the reliability the subscription has now.
    """

    def __init__(self, topic: str, current: str = BEST_EFFORT) -> None:
        self.topic = topic
        self.current = policy_name(current)

    def update(self, offered: Iterable[str]) -> ReliabilityChange | None:
        """The change to make for the publishers' offered reliabilities, or None (keep it)."""
        offered = list(offered)
        wanted = offered_reliability(offered)
        if wanted is None or wanted == self.current:
            return None
        change = ReliabilityChange(self.topic, self.current, wanted, len(offered))
        self.current = wanted
        return change


class SubscriptionHandover:
    """Make-before-break for one input whose subscription auto re-creates with another reliability.

    The new subscription is created first and the old one kept until the new one delivers a
    message the old one delivered already: from then on the new one has everything the old one
    would still give (it was matched before that message was published), so the old one can go
    without losing what sat in its queue. Until then both may deliver the same message; `offer`
    says which to take so that each stamp is taken once and in order. `kept` recent stamps are
    remembered (at least the queue depth: the lead one subscription can have over the other);
    after the old one went, at most that many duplicates are dropped (a publisher that repeats
    one stamp, e.g. a static camera_info, is not silenced).
    """

    def __init__(self, kept: int = 32) -> None:
        self._recent: collections.deque[int] = collections.deque(maxlen=kept)
        self._last: int | None = None
        self._kept = kept
        self.overlapping = False   # an old subscription is still there
        self._catch_up_left = 0    # it is gone; duplicates the new one may still hold

    def start(self) -> None:
        """A new subscription now exists beside the old one."""
        self.overlapping, self._catch_up_left = True, 0

    def old_gone(self) -> None:
        """The old subscription was destroyed."""
        self.overlapping, self._catch_up_left = False, self._kept

    def offer(self, stamp_ns: int, from_newest: bool) -> tuple[bool, bool]:
        """(take, retire_old) for a message of header stamp `stamp_ns` from the newest subscription
        or the old one. `retire_old`: the first duplicate from the newest proves the overlap."""
        if not (self.overlapping or self._catch_up_left):
            self._take(stamp_ns)
            return True, False
        duplicate = stamp_ns in self._recent
        if not from_newest:
            # Taken already, or older than one the newest gave (taking it would restart the pairing).
            if duplicate or (self._last is not None and stamp_ns < self._last):
                return False, False
            self._take(stamp_ns)
            return True, False
        if duplicate:
            if not self.overlapping:
                self._catch_up_left -= 1
            return False, self.overlapping
        self._catch_up_left = 0   # a fresh message: the newest is past what the old one gave
        self._take(stamp_ns)
        return True, False

    def _take(self, stamp_ns: int) -> None:
        self._recent.append(stamp_ns)
        self._last = stamp_ns
