"""The cloud's side of the encrypted MPC baseline (Schulze Darup et al., L-CSS 2018).

Scheme (input-constrained dense MPC, the paper's eq:LQ_merged with only the input box
eq:classic_u_cons): the proxy (key holder) solves

    min_z  ½ zᵀ H z + x0ᵀ F z     s.t.  u_min ≤ z_k ≤ u_max  (k = 0 … N−1)

by ``K_pg`` projected-gradient iterations ``z⁺ = Π_box(z − (1/L)(H z + Fᵀ x0))`` with
``L = λ_max(H)``. The affine part of each iteration,

    v = M z + N x0,     M = I − H/L  (Nm × Nm),   N = −Fᵀ/L  (Nm × n),

is evaluated by this module on Paillier ciphertexts of ``z`` and ``x0``; the proxy
decrypts ``v``, projects onto the box and re-encrypts. Paillier is only additively
homomorphic: a ciphertext can be multiplied by a *plaintext* integer, never by another
ciphertext. Hence, as in Schulze Darup et al. (and Alexandru, Morari, Pappas, CDC 2018,
client–server variant, where "the parameters of the system can be known by the server"),
the cloud holds ``M`` and ``N`` **in the clear** (as fixed-point integers
``M̂ = round(2^f M)``, ``N̂ = round(2^f N)``) and only ``x0`` and the iterates are encrypted.

What the cloud therefore learns: ``M`` and ``N``, i.e. ``H`` and ``F`` up to the one positive
factor ``1/L`` (the model enters ``H`` and ``F`` — this scheme does **not** hide the model or
spec(A) — Theorem 4 recovers ``A`` and ``B`` from ``(I − M, −Nᵀ)``; it hides the state, the
inputs and every iterate), the sizes ``N``, ``m``, ``n``, the
key length, the fixed-point scale, the iteration count ``K_pg`` per step and the timing of each
message. Output/state constraints (eq:classic_y_cons) are not covered: their projection is not
a cheap closed form, so the scheme drops them (the proxy's plain comparison loop drops them too).

Public key: only the Paillier modulus ``n`` (the generator is ``g = n + 1``, the convention of
tno.mpc.encryption_schemes.paillier and most libraries). A ciphertext is an element of ``Z*_{n²}``
sent as a big-endian unsigned integer of exactly ``ciphertext_bytes(n)`` = ``2·⌈bits(n)/8⌉`` bytes.

Homomorphisms used (Paillier 1999): ``E(a)·E(b) = E(a + b)`` and ``E(a)^k = E(k a)`` mod ``n²``;
a negative ``k`` uses the inverse ciphertext. ``Σ_j M̂_ij ẑ_j`` is computed per row by
simultaneous square-and-multiply (Straus' trick: the squarings are shared by the row).

Only gmpy2 is needed here (no key, no rclpy, no encryption library).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import gmpy2
import numpy as np
from numpy.typing import NDArray

from mpc_privacy_cloud.errors import CiphertextError  # defined with the project's other errors

__all__ = [
    "CiphertextError",
    "EncryptedGradientCloud",
    "EncryptedProblemData",
    "ciphertext_bytes",
    "coefficient_bytes",
    "decode_ciphertexts",
    "decode_coefficients",
    "encode_ciphertexts",
    "encode_coefficients",
    "homomorphic_affine",
    "modulus_bytes",
]

IntMatrix = NDArray[np.object_]


def modulus_bytes(n: int) -> int:
    """Byte length of the public modulus ``n`` (``⌈bits(n)/8⌉``)."""
    return (int(n).bit_length() + 7) // 8


def ciphertext_bytes(n: int) -> int:
    """Fixed byte length of one ciphertext in ``Z_{n²}``: ``2·⌈bits(n)/8⌉`` (512 for 2048-bit keys)."""
    return 2 * modulus_bytes(n)


def encode_ciphertexts(cts: Sequence[int], n: int) -> bytes:
    """Concatenate ciphertexts as fixed-length big-endian integers (``ciphertext_bytes(n)`` each)."""
    width = ciphertext_bytes(n)
    return b"".join(int(c).to_bytes(width, "big") for c in cts)


def decode_ciphertexts(blob: bytes | bytearray | Sequence[int], n: int, count: int) -> list[gmpy2.mpz]:
    """Split a blob into ``count`` ciphertexts and validate each.

    Raises :class:`CiphertextError` if the length is not ``count·ciphertext_bytes(n)`` or a
    value is not a unit of ``Z_{n²}`` (``0 < c < n²`` and ``gcd(c, n) = 1``): the cloud never
    computes on a malformed input.
    """
    data = bytes(blob)
    width = ciphertext_bytes(n)
    if len(data) != count * width:
        raise CiphertextError(f"expected {count} ciphertexts of {width} bytes ({count * width} bytes), "
                              f"got {len(data)} bytes")
    n2 = gmpy2.mpz(n) * n
    out = []
    for i in range(count):
        c = gmpy2.mpz(int.from_bytes(data[i * width:(i + 1) * width], "big"))
        if not 0 < c < n2 or gmpy2.gcd(c, n) != 1:
            raise CiphertextError(f"ciphertext {i} is not a unit modulo n²")
        out.append(c)
    return out


def coefficient_bytes(*matrices: IntMatrix) -> int:
    """Smallest byte width holding every entry of ``matrices`` as a signed two's-complement integer."""
    top = max((abs(int(v)) for mat in matrices for v in mat.ravel()), default=0)
    return max(1, (top.bit_length() + 8) // 8)


def encode_coefficients(mat: IntMatrix, width: int) -> bytes:
    """Row-major signed big-endian integers of ``width`` bytes (EncryptedProblem.m_hat / n_hat)."""
    return b"".join(int(v).to_bytes(width, "big", signed=True) for v in mat.ravel())


def decode_coefficients(blob: bytes | bytearray | Sequence[int], rows: int, cols: int, width: int) -> IntMatrix:
    """Inverse of :func:`encode_coefficients`; raises ``ValueError`` on a wrong length."""
    data = bytes(blob)
    if width < 1 or len(data) != rows * cols * width:
        raise ValueError(f"expected {rows}x{cols} coefficients of {width} bytes, got {len(data)} bytes")
    out = np.empty((rows, cols), dtype=object)
    flat = [int.from_bytes(data[i:i + width], "big", signed=True) for i in range(0, len(data), width)]
    out[...] = np.array(flat, dtype=object).reshape(rows, cols)
    return out


def _row_product(bases: Sequence[gmpy2.mpz], inverses: Sequence[gmpy2.mpz], row: Sequence[int],
                 n2: gmpy2.mpz) -> gmpy2.mpz:
    """``Π_j c_j^{row_j} mod n²`` (negative ``row_j`` via ``c_j^{-1}``), by Straus' simultaneous exponentiation."""
    terms = [(bases[j] if e > 0 else inverses[j], abs(int(e))) for j, e in enumerate(row) if e != 0]
    if not terms:
        return gmpy2.mpz(1)
    top = max(e for _, e in terms).bit_length()
    acc = gmpy2.mpz(1)
    for bit in range(top - 1, -1, -1):
        acc = acc * acc % n2
        for base, e in terms:
            if (e >> bit) & 1:
                acc = acc * base % n2
    return acc


def homomorphic_affine(matrix: IntMatrix, cts: Sequence[gmpy2.mpz], n: int,
                       offset: Sequence[gmpy2.mpz] | None = None) -> list[gmpy2.mpz]:
    """Ciphertexts of ``matrix @ dec(cts) (+ dec(offset))`` for an integer ``matrix`` in the clear.

    ``E(Σ_j a_ij v_j + o_i) = Π_j E(v_j)^{a_ij} · E(o_i)`` mod ``n²``. The result is not
    re-randomised (the proxy decrypts it; the cloud never forwards it to a third party).
    """
    n2 = gmpy2.mpz(n) * n
    inverses = [gmpy2.invert(c, n2) for c in cts]
    rows, cols = matrix.shape
    if cols != len(cts):
        raise ValueError(f"matrix has {cols} columns but {len(cts)} ciphertexts were given")
    out = []
    for i in range(rows):
        acc = _row_product(cts, inverses, matrix[i], n2)
        if offset is not None:
            acc = acc * offset[i] % n2
        out.append(acc)
    return out


@dataclass(frozen=True, eq=False)
class EncryptedProblemData:
    """Everything the cloud receives once per session/key (the EncryptedProblem message).

    ``n``: Paillier modulus (public key; ``g = n + 1``). ``horizon`` ``N``, ``n_inputs`` ``m``,
    ``n_states`` ``n_x``; ``frac_bits`` ``f`` (scale ``2^f`` of every encoded number; the cloud's
    results carry scale ``2^{2f}``); ``iterations`` ``K_pg``; ``m_hat`` ``(Nm, Nm)`` and ``n_hat``
    ``(Nm, n_x)`` the integer matrices ``round(2^f (I − H/L))`` and ``round(−2^f Fᵀ/L)``
    (object arrays of Python ints), in the clear by construction of the scheme. The box is *not*
    needed by the cloud (the proxy projects) and is not sent.
    """

    n: int
    horizon: int
    n_inputs: int
    n_states: int
    frac_bits: int
    iterations: int
    m_hat: IntMatrix
    n_hat: IntMatrix
    key_id: int = 0

    @property
    def n_vars(self) -> int:
        """``N·m``."""
        return self.horizon * self.n_inputs

    def to_wire(self) -> dict[str, object]:
        """The fields of an ``EncryptedProblem`` message (header and mechanism aside), bytes for ``uint8[]``."""
        width = coefficient_bytes(self.m_hat, self.n_hat)
        return {
            "key_id": self.key_id, "paillier_n": int(self.n).to_bytes(modulus_bytes(self.n), "big"),
            "key_bits": int(self.n).bit_length(), "ciphertext_bytes": ciphertext_bytes(self.n),
            "horizon": self.horizon, "n_inputs": self.n_inputs, "n_states": self.n_states,
            "n_vars": self.n_vars, "frac_bits": self.frac_bits, "iterations": self.iterations,
            "coefficient_bytes": width, "m_hat": encode_coefficients(self.m_hat, width),
            "n_hat": encode_coefficients(self.n_hat, width),
        }

    @classmethod
    def from_wire(cls, fields: dict[str, object]) -> EncryptedProblemData:
        """Rebuild the problem from the fields of :meth:`to_wire` (validated: sizes, lengths)."""
        def num(name: str) -> int:
            value = fields[name]
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name} must be a non-negative integer")
            return value

        raw_n = fields["paillier_n"]
        if not isinstance(raw_n, bytes | bytearray | list | tuple):
            raise ValueError("paillier_n must be bytes")
        n = int.from_bytes(bytes(raw_n), "big")
        N, m, nx, width = num("horizon"), num("n_inputs"), num("n_states"), num("coefficient_bytes")
        if (num("n_vars") != N * m or num("ciphertext_bytes") != ciphertext_bytes(n)
                or num("key_bits") != n.bit_length()):
            raise ValueError("n_vars, ciphertext_bytes or key_bits is inconsistent with the other fields")
        m_raw, n_raw = fields["m_hat"], fields["n_hat"]
        blob_types = bytes | bytearray | list | tuple
        if not isinstance(m_raw, blob_types) or not isinstance(n_raw, blob_types):
            raise ValueError("m_hat and n_hat must be bytes")
        return cls(n=n, horizon=N, n_inputs=m, n_states=nx, frac_bits=num("frac_bits"),
                   iterations=num("iterations"), m_hat=decode_coefficients(m_raw, N * m, N * m, width),
                   n_hat=decode_coefficients(n_raw, N * m, nx, width), key_id=num("key_id"))

    def __post_init__(self) -> None:
        if self.m_hat.shape != (self.n_vars, self.n_vars) or self.n_hat.shape != (self.n_vars, self.n_states):
            raise ValueError(f"matrix shapes {self.m_hat.shape}, {self.n_hat.shape} do not match "
                             f"N·m = {self.n_vars}, n = {self.n_states}")
        if self.n < 3 or self.n % 2 == 0:
            raise ValueError("the Paillier modulus must be an odd integer > 2")


@dataclass
class CloudCounters:
    """Work done by the cloud: iterations, wall and CPU (``time.thread_time``) seconds, bytes in and out."""

    iterations: int = 0
    seconds: float = 0.0
    cpu_seconds: float = 0.0
    bytes_in: int = 0
    bytes_out: int = 0
    rejected: int = 0
    per_step_seconds: list[float] = field(default_factory=list)


class EncryptedGradientCloud:
    """The honest-but-curious cloud: evaluates ``v = M̂ ẑ + N̂ x̂`` on ciphertexts.

    Per plant step the proxy sends ``E(x̂)`` once (:meth:`start_step`; the cloud precomputes
    ``E(N̂ x̂)``) and then one ``E(ẑ_j)`` per iteration (:meth:`iterate`), to which the cloud
    answers ``E(M̂ ẑ_j + N̂ x̂)``. Everything the cloud ever holds is public data and
    ciphertexts; it has no decryption capability.
    """

    def __init__(self, problem: EncryptedProblemData) -> None:
        self.problem = problem
        self.counters = CloudCounters()
        self._offset: list[gmpy2.mpz] | None = None
        self._step_seconds = 0.0

    def start_step(self, x_blob: bytes) -> None:
        """Receive ``E(x̂)`` (``n_states`` ciphertexts) and precompute ``E(N̂ x̂)`` for the step."""
        t0, c0 = time.perf_counter(), time.thread_time()
        pb = self.problem
        try:
            cts = decode_ciphertexts(x_blob, pb.n, pb.n_states)
        except CiphertextError:
            self.counters.rejected += 1
            raise
        self.counters.bytes_in += len(x_blob)
        self._offset = homomorphic_affine(pb.n_hat, cts, pb.n)
        self._step_seconds = time.perf_counter() - t0
        self.counters.seconds += self._step_seconds
        self.counters.cpu_seconds += time.thread_time() - c0

    def iterate(self, z_blob: bytes) -> bytes:
        """Receive ``E(ẑ_j)`` (``N·m`` ciphertexts) and return ``E(M̂ ẑ_j + N̂ x̂)`` as a blob."""
        if self._offset is None:
            raise RuntimeError("iterate() before start_step(): the cloud has no encrypted state")
        t0, c0 = time.perf_counter(), time.thread_time()
        pb = self.problem
        try:
            cts = decode_ciphertexts(z_blob, pb.n, pb.n_vars)
        except CiphertextError:
            self.counters.rejected += 1
            raise
        out = encode_ciphertexts(homomorphic_affine(pb.m_hat, cts, pb.n, self._offset), pb.n)
        dt = time.perf_counter() - t0
        self._step_seconds += dt
        self.counters.iterations += 1
        self.counters.seconds += dt
        self.counters.cpu_seconds += time.thread_time() - c0
        self.counters.bytes_in += len(z_blob)
        self.counters.bytes_out += len(out)
        return out

    def end_step(self) -> float:
        """Close the step: forget ``E(N̂ x̂)`` and return the cloud seconds spent on it."""
        self._offset = None
        spent = self._step_seconds
        self.counters.per_step_seconds.append(spent)
        self._step_seconds = 0.0
        return spent
