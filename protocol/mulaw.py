"""G.711 µ-law (PCMU) audio with numpy lookup tables: 16-bit linear PCM <-> 8-bit codes.

The 16-bit scaling is the usual one (bias 0x84, clip 32635): code 0x80 decodes to +32124 and
0xFF/0x7F to 0. Every 8-bit string is a valid payload, so decoding never fails.
"""

from __future__ import annotations

import numpy as np

PAYLOAD_TYPE = 0
CLOCK_RATE = 8000
PACKET_MS = 20
SAMPLES_PER_PACKET = CLOCK_RATE * PACKET_MS // 1000

_BIAS = 0x84
_CLIP = 32635


def _decode_table() -> np.ndarray:
    code = ~np.arange(256, dtype=np.int32) & 0xFF
    exponent = (code >> 4) & 0x07
    magnitude = (((code & 0x0F) << 3) + _BIAS << exponent) - _BIAS
    return np.where(code & 0x80, -magnitude, magnitude).astype(np.int16)


def _encode_table() -> np.ndarray:
    """Code for every int16 sample, indexed by the sample's uint16 bit pattern."""
    sample = np.arange(65536, dtype=np.int32)
    sample = np.where(sample >= 32768, sample - 65536, sample)
    sign = np.where(sample < 0, 0x80, 0)
    magnitude = np.minimum(np.abs(sample), _CLIP) + _BIAS
    exponent = np.floor(np.log2(magnitude)).astype(np.int32) - 7
    mantissa = (magnitude >> (exponent + 3)) & 0x0F
    return (~(sign | exponent << 4 | mantissa) & 0xFF).astype(np.uint8)


DECODE_TABLE = _decode_table()
ENCODE_TABLE = _encode_table()


def encode(samples: np.ndarray) -> bytes:
    """µ-law bytes of int16 samples."""
    return ENCODE_TABLE.take(np.asarray(samples, np.int16).view(np.uint16)).tobytes()


def decode(payload: bytes) -> np.ndarray:
    """int16 samples of µ-law bytes."""
    return DECODE_TABLE.take(np.frombuffer(payload, np.uint8))
