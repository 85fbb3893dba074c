"""Every byte that crosses a network, sans-IO: bytes in, typed events out.

Nothing here opens a socket, except `protocol.multicast`, the shared socket helpers.
"""

from protocol.errors import ProtocolError

__all__ = ["ProtocolError"]
