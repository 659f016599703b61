"""The key holder's side of the encrypted MPC: encode, encrypt, decrypt, project, re-encrypt.

One plant step (state ``x_k``, warm start ``z_0`` in the box):

1. proxy → cloud: ``E(x̂)`` (``n`` ciphertexts); the cloud precomputes ``E(N̂x̂)``;
2. for ``j = 0 … K_pg − 1``: proxy → cloud ``E(ẑ_j)`` (``Nm``); cloud → proxy
   ``E(M̂ẑ_j + N̂x̂)`` (``Nm``); the proxy decrypts, divides by ``2^{2f}`` and projects onto
   the box: ``z_{j+1}``;
3. the proxy applies the first block of ``z_{K_pg}``.

Per step: ``n + K_pg·Nm`` ciphertexts proxy → cloud and ``K_pg·Nm`` back, each
``2·⌈bits/8⌉`` bytes (512 bytes for a 2048-bit modulus). Everything sent is a byte blob of
ciphertexts or the public :class:`~mpc_privacy_cloud.encrypted.EncryptedProblemData`.

No rclpy import.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.encrypted import (
    EncryptedProblemData,
    decode_ciphertexts,
    encode_ciphertexts,
)
from mpc_privacy_plant.encrypted.keys import DEFAULT_KEY_BITS, PaillierSecret, generate_paillier_secret
from mpc_privacy_plant.encrypted.scheme import (
    DEFAULT_FRAC_BITS,
    DEFAULT_TOLERANCE,
    GradientMap,
    decode_scaled,
    encode_matrix,
    encode_vector,
    gradient_map,
    iterations_for_tolerance,
    solve_error_bound,
)
from mpc_privacy_plant.errors import OverflowRiskError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.keys import KeySerialisationError
from mpc_privacy_plant.models import PlantModel

__all__ = ["EncryptedMPCProxy", "EncryptedSolve", "EncryptedStep", "OverflowRiskError"]

Array = NDArray[np.float64]


@dataclass(frozen=True)
class EncryptedSolve:
    """One encrypted solve: ``z (Nm,)``, seconds at the proxy and in the cloud, bytes each way, error bound.

    ``proxy_cpu_seconds``: CPU time of the proxy's own work (``time.thread_time``, robust to other load).
    """

    z: Array
    proxy_seconds: float
    proxy_cpu_seconds: float
    cloud_seconds: float
    bytes_to_cloud: int
    bytes_from_cloud: int
    iterations: int
    error_bound: float


@dataclass
class WireLog:
    """Every byte string the proxy handed to the cloud (for the key-hygiene tests); off by default."""

    enabled: bool = False
    blobs: list[bytes] = field(default_factory=list)

    def add(self, blob: bytes) -> None:
        """Record ``blob`` when enabled."""
        if self.enabled:
            self.blobs.append(blob)


class EncryptedStep:
    """One plant step of the exchange, driven by the cloud's replies (what a proxy node needs).

    After construction :attr:`state_blob` (``E(x̂)``) and :attr:`iterate_blob` (``E(ẑ_0)``) are to be
    sent; each :meth:`on_reply` takes the cloud's ``E(M̂ẑ_j + N̂x̂)`` and returns the next ``E(ẑ_{j+1})``
    to send, or ``None`` after ``K_pg`` replies, when :attr:`z` is the solution. The time spent in
    these methods is the proxy's (wall ``proxy_seconds``, CPU ``proxy_cpu_seconds``).
    """

    def __init__(self, proxy: EncryptedMPCProxy, x0: Array, z0: Array) -> None:
        t0, c0 = time.perf_counter(), time.thread_time()
        self._proxy = proxy
        self.x0 = np.asarray(x0, dtype=np.float64).copy()
        self.iteration = 0
        self.bytes_to_cloud = 0
        self.bytes_from_cloud = 0
        f, gm = proxy.frac_bits, proxy.gm
        x_hat = encode_vector(self.x0, f)
        proxy._check_overflow(x_hat)
        self.z: Array = np.clip(np.asarray(z0, dtype=np.float64), gm.lo, gm.hi)
        self.state_blob = self._send(proxy._secret.encrypt_ints(x_hat))
        self.iterate_blob: bytes | None = self._send(proxy._secret.encrypt_ints(encode_vector(self.z, f)))
        self.proxy_seconds = time.perf_counter() - t0
        self.proxy_cpu_seconds = time.thread_time() - c0

    def _send(self, cts: list[int]) -> bytes:
        blob = encode_ciphertexts(cts, self._proxy._secret.public_n)
        self.bytes_to_cloud += len(blob)
        self._proxy.wire.add(blob)
        return blob

    @property
    def done(self) -> bool:
        """All ``K_pg`` replies have been processed."""
        return self.iteration >= self._proxy.iterations

    def on_reply(self, reply: bytes) -> bytes | None:
        """Decrypt the cloud's gradient step, project onto the box; the next iterate's blob or ``None``.

        Raises :class:`~mpc_privacy_cloud.encrypted.CiphertextError` on a malformed reply and
        ``RuntimeError`` on a reply after the last iteration.
        """
        if self.done:
            raise RuntimeError("reply after the last iteration of this step")
        t0, c0 = time.perf_counter(), time.thread_time()
        px = self._proxy
        v = px._secret.decrypt_ints(decode_ciphertexts(reply, px._secret.public_n, px.gm.n_vars))
        self.bytes_from_cloud += len(reply)
        self.z = np.clip(decode_scaled(v, px.frac_bits), px.gm.lo, px.gm.hi)
        self.iteration += 1
        out = None if self.done else self._send(px._secret.encrypt_ints(encode_vector(self.z, px.frac_bits)))
        self.iterate_blob = out
        self.proxy_seconds += time.perf_counter() - t0
        self.proxy_cpu_seconds += time.thread_time() - c0
        return out

    def result(self, cloud_seconds: float = float("nan")) -> EncryptedSolve:
        """The finished solve (raises ``RuntimeError`` before the last reply)."""
        if not self.done:
            raise RuntimeError(f"step not finished: {self.iteration} of {self._proxy.iterations} replies")
        px = self._proxy
        return EncryptedSolve(z=self.z.copy(), proxy_seconds=self.proxy_seconds,
                              proxy_cpu_seconds=self.proxy_cpu_seconds, cloud_seconds=cloud_seconds,
                              bytes_to_cloud=self.bytes_to_cloud, bytes_from_cloud=self.bytes_from_cloud,
                              iterations=px.iterations,
                              error_bound=solve_error_bound(px.gm, self.x0, px.frac_bits, px.iterations))


class EncryptedMPCProxy:
    """The proxy of the encrypted baseline (Schulze Darup et al. 2018) for one model and horizon.

    Parameters
    ----------
    model:
        The plant; its ``u_min``/``u_max`` form the box, its output bounds are *not* used.
    N:
        Horizon.
    key_bits:
        Paillier modulus length (default 2048; smaller only with ``test_key=True``).
    frac_bits:
        Fixed-point fractional bits ``f`` (scale ``2^-f``).
    tol:
        A priori tolerance of ``K_pg`` (:func:`~mpc_privacy_plant.encrypted.scheme.iterations_for_tolerance`).
    iterations:
        Override ``K_pg`` (``None``: from ``tol``).
    test_key:
        Allow ``key_bits < 2048`` (tests only).
    secret:
        Reuse an existing key (tests share one to save key generation).
    """

    def __init__(self, model: PlantModel, N: int, *, key_bits: int = DEFAULT_KEY_BITS,
                 frac_bits: int = DEFAULT_FRAC_BITS, tol: float = DEFAULT_TOLERANCE,
                 iterations: int | None = None, test_key: bool = False,
                 secret: PaillierSecret | None = None) -> None:
        if not 1 <= frac_bits <= 256:
            raise ValueError("frac_bits must lie in 1 … 256")
        self.model = model
        self.gm: GradientMap = gradient_map(model.dense(N), model.u_min, model.u_max)
        self.frac_bits = int(frac_bits)
        self.iterations = iterations_for_tolerance(self.gm, tol) if iterations is None else int(iterations)
        if self.iterations < 1:
            raise ValueError("iterations must be >= 1")
        self._secret = secret if secret is not None else generate_paillier_secret(key_bits, test_key=test_key)
        self.key_id = secrets.randbits(64) or 1
        self.wire = WireLog()
        self._m_hat = encode_matrix(self.gm.M, self.frac_bits)
        self._n_hat = encode_matrix(self.gm.N, self.frac_bits)
        self._max_m_row = max(sum(abs(int(v)) for v in row) for row in self._m_hat)
        self._max_n_row = max(sum(abs(int(v)) for v in row) for row in self._n_hat)

    @property
    def key_bits(self) -> int:
        """Length of the Paillier modulus in bits."""
        return self._secret.bits

    def problem(self) -> EncryptedProblemData:
        """The public data the cloud receives once (public modulus and the matrices in the clear)."""
        return EncryptedProblemData(
            n=self._secret.public_n, horizon=self.gm.horizon, n_inputs=self.gm.m,
            n_states=self.gm.n_states, frac_bits=self.frac_bits, iterations=self.iterations,
            m_hat=self._m_hat, n_hat=self._n_hat, key_id=self.key_id)

    def _check_overflow(self, x_hat: list[int]) -> None:
        z_hat_max = int(np.ceil(self.gm.z_max * 2**self.frac_bits)) + 1
        bound = self._max_m_row * z_hat_max + self._max_n_row * max((abs(v) for v in x_hat), default=0)
        if 2 * bound >= self._secret.public_n:
            raise OverflowRiskError("|M̂ẑ + N̂x̂| may reach n/2: use a longer key or fewer fractional bits")

    def begin_step(self, x0: Array, z0: Array) -> EncryptedStep:
        """Start the encrypted solve at state ``x0`` from the warm start ``z0`` (event-driven form for nodes)."""
        return EncryptedStep(self, x0, z0)

    def solve(self, x0: Array, z0: Array, start_step: Callable[[bytes], None],
              iterate: Callable[[bytes], bytes], *,
              cloud_clock: Callable[[], float] | None = None) -> EncryptedSolve:
        """Run ``K_pg`` encrypted iterations at state ``x0`` from ``z0`` through the cloud callables.

        ``start_step(blob)`` sends ``E(x̂)``; ``iterate(blob) -> blob`` sends ``E(ẑ_j)`` and returns
        ``E(M̂ẑ_j + N̂x̂)``. Proxy time is measured inside :class:`EncryptedStep` only; the time spent
        in the callables is the cloud's (plus transport), or what ``cloud_clock`` reports.
        """
        t0 = time.perf_counter()
        step = self.begin_step(x0, z0)
        start_step(step.state_blob)
        blob: bytes | None = step.iterate_blob
        while blob is not None:
            blob = step.on_reply(iterate(blob))
        wall = time.perf_counter() - t0
        cloud = wall - step.proxy_seconds if cloud_clock is None else cloud_clock()
        return step.result(cloud)

    def secret_integers_for_tests(self) -> tuple[int, ...]:
        """``p, q, λ`` of the key (key-hygiene tests only)."""
        return self._secret.secret_integers()

    def __repr__(self) -> str:
        return (f"<EncryptedMPCProxy N={self.gm.horizon} K_pg={self.iterations} f={self.frac_bits} "
                f"{self._secret!r}>")

    def __reduce__(self) -> str | tuple[Any, ...]:
        raise KeySerialisationError("EncryptedMPCProxy holds the Paillier private key and cannot be serialised")
