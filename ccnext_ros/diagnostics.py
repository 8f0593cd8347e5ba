"""The depth node's status figures as a `diagnostic_msgs/DiagnosticArray` for /diagnostics.

Follows diagnostic_updater's conventions: one DiagnosticStatus per node named
`<node name>: <namespace>`, a hardware_id (the camera's frame_id, "none" until an image came),
the figures as string key/values, and a level with a one-line message:

    ERROR  the backend is stalled: the pair in progress is past its deadline (a stuck or stopped
           backend, not a busy one); the backend failed on a pair in this period (and none
           was published)
    WARN   no input for a whole period while the input topics have publishers;
           more than `drop_share_warn` of the period's pairs dropped because the backend was busy;
           input warnings in this period and nothing published
    OK     otherwise (also while idle: no subscribers, nothing to compute)

With several rigs (parameter `rigs`) each rig has its own pair of statuses, `... rig <name>`.
`calibration_status` is a second status, `<node name>: <namespace> calibration`: the newest
calibration health check (ccnext_core.stereo.calibration_health), WARN with the failed checks' figures
and likely causes, OK with the figures.
"""

from __future__ import annotations

from dataclasses import dataclass

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from ccnext_core.stereo.calibration_health import CalibrationHealth

DEFAULT_DROP_SHARE_WARN = 0.5


@dataclass(frozen=True)
class StatusFigures:
    """What one status period saw. Rates per second over `period_s`; counts within the period."""

    period_s: float
    left_images_per_s: float
    right_images_per_s: float
    pairs_per_s: float
    outputs_per_s: float
    pairs: int                      # complete pairs formed
    outputs: int                    # pairs published
    dropped_newer: int              # pairs replaced in the one-slot queue (backend busy)
    dropped_newer_total: int
    dropped_unpaired_total: int     # images the pairing discarded without a partner
    median_latency_s: float | None  # None: nothing published
    backend: str
    idle: bool                      # no output has a subscriber
    input_publishers: int           # publishers on the input image topics
    input_warnings: int             # input problems (bad image, calibration, stamps, ...) this period
    backend_failures: int           # backend exceptions this period
    last_problem: str = ""          # the newest warning text, for the message
    stalled_s: float | None = None  # seconds the pair in progress has taken, once past its deadline
    median_compute_s: float | None = None  # the backend's part of the latency; None: nothing published
    median_queued_s: float | None = None   # ... and the wait behind the previous pair (newest-pair-only)


def level_and_message(figures: StatusFigures,
                      drop_share_warn: float = DEFAULT_DROP_SHARE_WARN) -> tuple[bytes, str]:
    """(DiagnosticStatus level, one-line message) of one period, by the rules in the module docstring."""
    f = figures
    if f.stalled_s is not None:   # before the drop rule: pairs pile up behind a stall, not a slow backend
        return DiagnosticStatus.ERROR, (f"backend {f.backend} stalled: no answer for {f.stalled_s:.0f} s "
                                        "(past its deadline)")
    if f.backend_failures and not f.outputs:
        return DiagnosticStatus.ERROR, f"backend {f.backend} failed: {f.last_problem}".rstrip(": ")
    images = f.left_images_per_s + f.right_images_per_s
    if f.input_publishers and images == 0:
        return DiagnosticStatus.WARN, (f"no input for {f.period_s:.1f} s although {f.input_publishers} "
                                       "publisher(s) exist (QoS or transport?)")
    if f.pairs and f.dropped_newer > drop_share_warn * f.pairs:
        return DiagnosticStatus.WARN, (f"{f.dropped_newer} of {f.pairs} pairs dropped: the backend is "
                                       "slower than the input")
    if f.input_warnings and not f.outputs and not f.idle:
        return DiagnosticStatus.WARN, f"input problems, nothing published: {f.last_problem}"
    if f.idle:
        return DiagnosticStatus.OK, "idle: no subscribers"
    return DiagnosticStatus.OK, "ok"


def _ms(seconds: float | None) -> str:
    return "n/a" if seconds is None else f"{1e3 * seconds:.0f} ms"


def _values(figures: StatusFigures) -> list[KeyValue]:
    f = figures
    latency = "n/a" if f.median_latency_s is None else f"{1e3 * f.median_latency_s:.0f} ms"
    pairs = {
        "input left (img/s)": f"{f.left_images_per_s:.2f}",
        "input right (img/s)": f"{f.right_images_per_s:.2f}",
        "pairs (1/s)": f"{f.pairs_per_s:.2f}",
        "output (1/s)": f"{f.outputs_per_s:.2f}",
        "dropped pairs, newer arrived (period)": str(f.dropped_newer),
        "dropped pairs, newer arrived (total)": str(f.dropped_newer_total),
        "unpaired images (total)": str(f.dropped_unpaired_total),
        "median latency": latency,
        "median backend compute": _ms(f.median_compute_s),
        "median queued behind the previous pair": _ms(f.median_queued_s),
        "backend": f.backend,
        "idle (no subscribers)": str(f.idle).lower(),
        "input publishers": str(f.input_publishers),
        "input warnings (period)": str(f.input_warnings),
        "backend failures (period)": str(f.backend_failures),
        "stalled (s)": "no" if f.stalled_s is None else f"{f.stalled_s:.1f}",
        "period (s)": f"{f.period_s:.2f}",
    }
    return [KeyValue(key=key, value=value) for key, value in pairs.items()]


def diagnostic_name(node_name: str, namespace: str, rig: str = "") -> str:
    """`depth_node: /stereo` (the namespace as the node sees it, "/" at the root); one rig of several
    (parameter `rigs`): `depth_node: /stereo rig front`."""
    return f"{node_name}: {namespace or '/'}" + (f" rig {rig}" if rig else "")


def build_diagnostics(figures: StatusFigures, node_name: str, namespace: str, hardware_id: str,
                      stamp: object, drop_share_warn: float = DEFAULT_DROP_SHARE_WARN,
                      rig: str = "") -> DiagnosticArray:
    """DiagnosticArray with one status for the node (or its rig `rig`); `stamp` is a
    builtin_interfaces/Time."""
    level, message = level_and_message(figures, drop_share_warn)
    status = DiagnosticStatus(level=level, name=diagnostic_name(node_name, namespace, rig), message=message,
                              hardware_id=hardware_id or "none", values=_values(figures))
    array = DiagnosticArray(status=[status])
    array.header.stamp = stamp
    return array


def calibration_status(health: CalibrationHealth, node_name: str, namespace: str,
                       hardware_id: str, rig: str = "") -> DiagnosticStatus:
    """DiagnosticStatus of one calibration health check: WARN naming every failed check, else OK;
    one key/value per check (its figure)."""
    level = DiagnosticStatus.OK if health.ok else DiagnosticStatus.WARN
    return DiagnosticStatus(level=level, name=f"{diagnostic_name(node_name, namespace, rig)} calibration",
                            message=health.summary(), hardware_id=hardware_id or "none",
                            values=[KeyValue(key=check.name, value=check.figure) for check in health.checks])
