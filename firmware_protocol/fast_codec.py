"""Gone: the message codecs are cantools (:mod:`cantools_codec`, the oracle and the
cold path) and the compiled plans (:mod:`njit_frames`, the hot path).

Only ``field_names`` is left here, re-exported for the one importer not yet moved
to :mod:`firmware_protocol.messages`; delete this module with that import.
"""

from .messages import field_names

__all__ = ["field_names"]
