"""The exception types the protocol layer raises on bad frames or values.

Callers catch :class:`ProtocolError`; the subclasses only say *what* was wrong
so the serial stream decoder (and logs) can count each kind separately.
"""


class ProtocolError(ValueError):
    """Malformed, unknown or out-of-range protocol data.

    Every decoder in :mod:`firmware_protocol` raises only this (or a subclass)
    on malformed input, and the encoders raise it for values the wire cannot
    carry, so a caller handles exactly one exception type. It subclasses
    ``ValueError`` because a bad frame is bad *data*, not a bug in the caller.
    """


class FramingError(ProtocolError):
    """Not a frame this protocol sends.

    Serial: not valid COBS, empty, or longer than any message. CAN: a remote,
    error or CAN FD frame.
    """


class ChecksumError(ProtocolError):
    """Serial frame CRC does not match its content."""


class UnknownMessageError(ProtocolError):
    """Frame id is not a standard 11-bit id, or its cmd_id is not in rig.dbc."""


class LengthError(ProtocolError):
    """Frame data length differs from the DBC length of its message."""


class SignalValueError(ProtocolError):
    """A signal value is outside its DBC range or not a valid enum value."""


class VersionMismatchError(ProtocolError):
    """The peer cannot run with this side: an incompatible protocol major version, or
    (the subclass) encoders counted differently from this host's rig config."""


class EncoderMismatchError(VersionMismatchError):
    """The driver counts its encoders differently from the host's rig config, or a driver
    that must report them did not.

    A subclass of VersionMismatchError: found in the same handshake, with the same
    consequence (the host must not ENABLE), so a host that refuses a version mismatch
    refuses this too."""
