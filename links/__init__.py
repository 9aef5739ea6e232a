"""Everything that crosses a wire: serial ports, NMEA, the magnetometer protocol, the
MAVLink FC link, Zenoh telemetry. Each link owns its device, its framing, its reconnect
and its counters, and hands out typed measurements (``Chunk``s, see ``links.base``)."""
from . import frames
from .base import Chunk, Clock, Decoder, Sink
from .mag import MagDecoder, MagDecoderConfig, encode_mag_line
from .nmea import (
    NOMINAL_SIGMA_M, GnssDecoder, GnssDecoderConfig, NmeaFramer, encode_gnss_epoch, encode_sentence, nmea_checksum,
    sentence_type,
)
from .serial import SerialConfig, SerialLink

__all__ = [
    "frames", "Chunk", "Clock", "Decoder", "Sink",
    "MagDecoder", "MagDecoderConfig", "encode_mag_line", "NOMINAL_SIGMA_M", "GnssDecoder", "GnssDecoderConfig",
    "NmeaFramer", "encode_gnss_epoch", "encode_sentence", "nmea_checksum", "sentence_type",
    "SerialConfig", "SerialLink",
]
