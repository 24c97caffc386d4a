"""Recording what the autopilot link saw, decided and sent (``fbnav link --record RUN.mcap``).

Channels (``log_time`` = the autopilot's boot time of the value, as in every fbnav MCAP):

====================  ======================  ==========================================================
topic                 schema                  content
====================  ======================  ==========================================================
``/attitude``         fbnav.Attitude          every ATTITUDE sample
``/air_data``         fbnav.AirData           every VFR_HUD sample
``/gps``              fbnav.Gps               every GPS_RAW_INT sample, ``used`` false while spoofing
                                              is flagged
``/nav/solution``     fbnav.NavSolution       the main estimate at up to 10 Hz
``/vision/odometry``  fbnav.FrameMotion       each frame the visual odometry paired (displacement
                                              or failure), as in ``fbnav replay``; only with odometry
``/link/event``       fbnav.LinkEvent         every announcement (kind, STATUSTEXT text, severity)
``/link/output``      fbnav.LinkOutput        every position sent, every stop, every source-set switch
====================  ======================  ==========================================================

Metadata: ``config`` (every ``section.key`` of the run configuration), ``link`` (profile,
version) and ``time`` (``unix_minus_boot_s``: UTC Unix seconds minus boot seconds, from the
autopilot's SYSTEM_TIME while GPS was trusted; written when first known and again if it moves by
more than :data:`TIME_REWRITE_S`, e.g. after a reboot; ``fbnav export`` uses it for UTC times).
"""

from __future__ import annotations

from typing import Any

from fusion.config import FbnavConfig, config_to_mapping
from fusion.link_logic import GpsTimeReference, LinkEvent
from fusion.types import AirDataSample, AttitudeSample, FrameMotion, GpsSample, NavSolution
from logs import mcap_io as ch

EVENT_TOPIC = "/link/event"
OUTPUT_TOPIC = "/link/output"
TIME_METADATA = "time"
TIME_REWRITE_S = 0.5
"""The ``time`` metadata is written again when the boot-to-UTC offset moves by more than this (s)."""


def _json_schema(title: str, **types: str) -> dict[str, Any]:
    return {"title": title, "type": "object",
            "properties": {k: {"type": v} for k, v in types.items()}}


EVENT_SCHEMA = _json_schema("fbnav.LinkEvent", t_s="number", kind="string", text="string",
                            severity="integer")
OUTPUT_SCHEMA = _json_schema("fbnav.LinkOutput", t_s="number", kind="string", profile="string",
                             source="string", eph_m="number", lat_deg="number", lon_deg="number",
                             north_m="number", east_m="number", propagated_s="number",
                             source_set="integer")


def _flat(mapping: dict[str, Any], prefix: str = "") -> dict[str, str]:
    out: dict[str, str] = {}
    for k, v in mapping.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = str(v)
    return out


class LinkRecorder:
    """Writes the link's channels to an :class:`logs.mcap_io.McapRecorder` (module docstring)."""

    def __init__(self, recorder: Any, config: FbnavConfig) -> None:
        self.rec, self.profile = recorder, config.link.profile
        self._unix_minus_boot: float | None = None
        recorder.add_metadata("config", _flat(config_to_mapping(config)))
        recorder.add_metadata("link", {"profile": self.profile})

    def sample(self, item: Any, gps_used: bool) -> None:
        """An ATTITUDE / VFR_HUD / GPS sample (other decoded items are not recorded)."""
        topic = {AttitudeSample: ch.ATTITUDE, AirDataSample: ch.AIR_DATA,
                 GpsSample: ch.GPS}.get(type(item))
        if topic is not None and item.t_s >= 0.0:
            extra = {"used": gps_used, "ignored": ""} if topic == ch.GPS else {}
            self.rec.write_json(topic, ch.sample_record(item, **extra), item.t_s)

    def solution(self, sol: NavSolution) -> None:
        self.rec.write_json(ch.NAV_SOLUTION, ch.solution_record(sol), sol.t_s)

    def odometry(self, t_s: float, frame_index: int, height: tuple[float, float],
                 motion: FrameMotion | None, failure: str) -> None:
        """A frame the navigator's odometer paired (:func:`logs.mcap_io.odometry_record`)."""
        self.rec.write_json(ch.VISION_ODOMETRY,
                            ch.odometry_record(t_s, frame_index, height, motion, failure), t_s)

    def event(self, event: LinkEvent) -> None:
        self.rec.write_json(EVENT_TOPIC, {"t_s": event.t_s, "kind": event.kind, "text": event.text,
                                          "severity": int(event.severity)},
                            max(event.t_s, 0.0), schema_name="fbnav.LinkEvent", schema=EVENT_SCHEMA)

    def output(self, t_s: float, kind: str, record: dict[str, Any]) -> None:
        self.rec.write_json(OUTPUT_TOPIC, {"t_s": t_s, "kind": kind, "profile": self.profile,
                                           **record}, max(t_s, 0.0),
                            schema_name="fbnav.LinkOutput", schema=OUTPUT_SCHEMA)

    def time_reference(self, ref: GpsTimeReference, source: str) -> None:
        """The boot-to-UTC mapping, as the ``time`` metadata record (when new or moved)."""
        offset = ref.unix_s - ref.boot_s
        if self._unix_minus_boot is not None and abs(offset - self._unix_minus_boot) <= TIME_REWRITE_S:
            return
        self._unix_minus_boot = offset
        self.rec.add_metadata(TIME_METADATA, {"unix_minus_boot_s": repr(offset), "source": source})

    def finish(self) -> None:
        self.rec.finish()
