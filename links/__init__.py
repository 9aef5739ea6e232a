"""Everything that crosses a wire: serial ports, NMEA, the magnetometer protocol, the
MAVLink FC link, Zenoh telemetry. Each link owns its device, its framing, its reconnect
and its counters, and hands out typed measurements (``Chunk``s, see ``links.base``)."""
from . import frames
from .base import Chunk, Clock, Decoder, Sink
from .fc import FcLink, FcLinkConfig
from .fc_connection import MavlinkEndpoint, parse_connection
from .clockmap import ClockMap, ClockMapConfig
from .fc_decoder import FcDecoder, FcDecoderConfig
from .fc_messages import CommandAck, FcLocalPosition, FcStatus, FcText, TimesyncRequest
from .fc_rates import StreamRates
from .forward import READ_ONLY_COMMANDS, ForwardConfig, Forwarder, parse_endpoint
from .mavlink_framing import PAYLOAD_LIMITS, MavlinkFramer
from .px4 import PX4_MODES, px4_custom_mode, px4_mode_name
from .signing import (
    PX4_UNSIGNED_ALLOWED, SigningKeyError, SigningVerifier, advance_signing, enable_signing, load_signing_key,
    signing_timestamp,
)
from .timesync import FcClock, FcClockConfig, TimeSync, TimesyncConfig
from .mag import AXES, MagDecoder, MagDecoderConfig, encode_mag_line
from .nmea import (
    NOMINAL_SIGMA_M, GnssDecoder, GnssDecoderConfig, NmeaFramer, encode_gnss_epoch, encode_sentence, nmea_checksum,
    sentence_type,
)
from .serial import SerialConfig, SerialLink
from .telemetry import (
    FILE_FIELDS, RATE_LIMITED_TOPICS, TOPICS, SessionConfig, Telemetry, TelemetryConfig, encode, open_session,
    resolve_session_files, zenoh_config_json5,
)

__all__ = [
    "frames", "Chunk", "Clock", "Decoder", "Sink",
    "StreamRates", "READ_ONLY_COMMANDS", "ForwardConfig", "Forwarder", "parse_endpoint", "ClockMap", "ClockMapConfig", "MavlinkFramer", "TimeSync", "TimesyncConfig", "TimesyncRequest",
    "FcLink", "FcLinkConfig", "MavlinkEndpoint", "parse_connection", "PAYLOAD_LIMITS", "PX4_UNSIGNED_ALLOWED",
    "SigningKeyError", "SigningVerifier", "advance_signing", "enable_signing", "load_signing_key", "signing_timestamp",
    "PX4_MODES", "CommandAck", "FcClock",
    "FcClockConfig", "FcDecoder", "FcDecoderConfig", "FcLocalPosition", "FcStatus", "FcText", "px4_custom_mode",
    "px4_mode_name",
    "AXES", "MagDecoder", "MagDecoderConfig", "encode_mag_line", "NOMINAL_SIGMA_M", "GnssDecoder", "GnssDecoderConfig",
    "NmeaFramer", "encode_gnss_epoch", "encode_sentence", "nmea_checksum", "sentence_type",
    "SerialConfig", "SerialLink",
    "FILE_FIELDS", "resolve_session_files", "RATE_LIMITED_TOPICS", "TOPICS", "SessionConfig", "Telemetry", "TelemetryConfig", "encode", "open_session",
    "zenoh_config_json5",
]
