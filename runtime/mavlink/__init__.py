"""MAVLink for the online loop (docs/design.md section 6): tag interesting frames to the autopilot
and the ground station, geotagged, tunable live, optionally signed.

One :class:`MavlinkLink` is one MAVLink 2 component on one pymavlink link (``udpout:``,
``udpin:``, ``udp:``, ``udpbcast:``, ``tcp:``, ``tcpin:`` URLs, or a serial device as
``/dev/ttyUSB0`` or ``/dev/ttyUSB0,921600``):

- **Identity.** Component 191 (MAV_COMP_ID_ONBOARD_COMPUTER) of the autopilot's system: the
  system id is ``--mavlink-sysid`` if given, else learned from the first autopilot HEARTBEAT
  (component 1, a real autopilot type; with a key, a validly signed one); until then 1, the
  ArduPilot/PX4 default, so that a
  peer listening on UDP hears us at all. HEARTBEAT at 1 Hz as MAV_TYPE_ONBOARD_CONTROLLER,
  MAV_AUTOPILOT_INVALID, MAV_STATE_ACTIVE.
- **Geotags and time.** The receiver feeds the loop's VehicleState; the loop geotags a frame
  with the latest position only if it is at most INT_GEO_AGE seconds old, and the messages use
  that same geotag (lat/lon/alt 0 and a STATUSTEXT saying why when there is none).
  ``time_utc`` is the autopilot's SYSTEM_TIME carried forward (0 until one arrived);
  ``time_boot_ms`` is this component's uptime.
- **Per interesting frame** CAMERA_IMAGE_CAPTURED, STATUSTEXT and NAMED_VALUE_INT ``INT_FRAME``;
  NAMED_VALUE_FLOAT ``INT_SCORE`` = the raw score at most INT_STREAM_HZ per second. What is sent
  for a frame is one MessageRecord in the events log; parameter changes, commands and link
  events are AuditRecords.
- **Signing.** With a key (sha256 of a passphrase, as MAVProxy's ``signing key`` derives it)
  every message sent is signed, and input that is unsigned or badly signed is rejected except
  HEARTBEAT and RADIO_STATUS, which still name nothing: only signed traffic sets the system id,
  the autopilot, its position and time. The signing timestamp never goes back, across restarts
  too (``STATE.signing``). Without a key, everything is accepted.
- **Floods.** Commands that run on the loop are rate-limited (``LOOP_COMMANDS``), merged while
  waiting and refused when the loop's queue is full, all answered; identical audits within a
  second are one counted record.

The modules, one job each: ``transport`` (URLs, keys, the connection, signing, the queue and the
two threads), ``messages`` (what is sent), ``protocol`` (what is received: the autopilot,
PARAM_*, commands), ``audit`` (the aggregated audit trail), ``link`` (:class:`MavlinkLink`,
wiring them beside the loop).
"""

from vismem.runtime.mavlink.link import MavlinkLink
from vismem.runtime.mavlink.messages import statustext_chunks
from vismem.runtime.mavlink.protocol import CMD_MARK_UNINTERESTING, CMD_RESET_MEMORY
from vismem.runtime.mavlink.transport import (
    COMPONENT_ID,
    MavlinkOptions,
    load_key,
    parse_url,
    passphrase_key,
    signing_timestamp_path,
)

__all__ = [
    "MavlinkLink",
    "MavlinkOptions",
    "parse_url",
    "load_key",
    "passphrase_key",
    "signing_timestamp_path",
    "statustext_chunks",
    "COMPONENT_ID",
    "CMD_RESET_MEMORY",
    "CMD_MARK_UNINTERESTING",
]
