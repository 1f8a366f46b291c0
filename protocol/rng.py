"""Sources of Gaussian randomness for sharing polynomials and masks.

Randomness that protects secrets comes from a CSPRNG: :class:`ChaChaGaussian` turns a
ChaCha20 keystream, keyed from OS entropy by the caller, into normal deviates. Tests inject
:class:`SeededGaussian`, a seeded numpy generator, so every protocol run is reproducible. Both
satisfy :class:`GaussianSource`, which is all the protocol code ever asks for.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms
from numpy.typing import NDArray

from swarmshare.protocol.errors import SchemeError

_TWO_POW_53 = float(2**53)


class GaussianSource(Protocol):
    """Anything that draws independent N(0, 1) samples of a given shape."""

    def normal(self, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """Return an array of ``shape`` filled with standard normal samples."""
        ...


class SeededGaussian:
    """Deterministic source for tests and simulations; never for protecting secrets.

    Parameters
    ----------
    seed:
        Seed of a numpy PCG64 generator.
    """

    def __init__(self, seed: int) -> None:
        self._gen = np.random.default_rng(seed)

    def normal(self, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """Standard normal samples of ``shape``."""
        return self._gen.standard_normal(shape)


class ChaChaGaussian:
    """CSPRNG-backed normal sampler: ChaCha20 keystream, 53-bit uniforms, Box–Muller.

    Parameters
    ----------
    key:
        32 secret bytes; production callers pass ``os.urandom(32)``.
    nonce:
        16 bytes (ChaCha20's counter and nonce); any fixed value is fine for a fresh key.
    """

    def __init__(self, key: bytes, nonce: bytes = bytes(16)) -> None:
        if len(key) != 32 or len(nonce) != 16:
            raise SchemeError("ChaCha20 needs a 32-byte key and a 16-byte nonce")
        self._stream = Cipher(algorithms.ChaCha20(key, nonce), mode=None).encryptor()

    def _uniform(self, count: int) -> NDArray[np.float64]:
        """``count`` uniforms in (0, 1]: 53 random bits each, never exactly zero."""
        raw = self._stream.update(bytes(8 * count))
        bits = np.frombuffer(raw, dtype="<u8") >> np.uint64(11)
        return np.asarray((bits.astype(np.float64) + 1.0) / _TWO_POW_53, dtype=np.float64)

    def normal(self, shape: tuple[int, ...]) -> NDArray[np.float64]:
        """Standard normal samples of ``shape`` (Box–Muller on keystream uniforms)."""
        count = int(np.prod(shape, dtype=np.int64))
        pairs = (count + 1) // 2
        u1 = self._uniform(pairs)
        u2 = self._uniform(pairs)
        radius = np.sqrt(-2.0 * np.log(u1))
        angle = 2.0 * np.pi * u2
        samples = np.concatenate([radius * np.cos(angle), radius * np.sin(angle)])
        return samples[:count].reshape(shape)
