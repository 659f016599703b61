"""The encrypted MPC baseline (Schulze Darup et al. 2018): projected gradient on Paillier ciphertexts.

Keys: the tests use 512-bit moduli (``test_key=True``) so that the module stays well under a minute
(a 2048-bit encryption costs ~6 ms here, a 512-bit one ~0.2 ms); the arithmetic, the encoding and
the error bounds do not depend on the modulus length once ``n/2`` exceeds the encoded products
(checked by the proxy, :class:`OverflowRiskError`). One smoke test runs a full step with a 2048-bit key.
"""

from __future__ import annotations

import copy
import pickle

import gmpy2
import numpy as np
import pytest

from mpc_privacy_cloud.encrypted import (
    CiphertextError,
    EncryptedGradientCloud,
    EncryptedProblemData,
    ciphertext_bytes,
    decode_ciphertexts,
    encode_ciphertexts,
    homomorphic_affine,
)
from mpc_privacy_cloud.qp import ClarabelQPSolver
from mpc_privacy_plant.encrypted import (
    DEFAULT_TOLERANCE,
    EncryptedMPCProxy,
    OverflowRiskError,
    encrypted_closed_loop,
    generate_paillier_secret,
    gradient_map,
    iteration_error_bound,
    iterations_for_tolerance,
    projected_gradient,
)
from mpc_privacy_plant.encrypted.scheme import decode_scaled, encode_matrix, encode_vector, shift_warm_start
from mpc_privacy_plant.mechanisms.keys import KeySerialisationError
from mpc_privacy_plant.models import quadruple_tank

TEST_BITS = 512


@pytest.fixture(scope="module")
def secret():
    """One 512-bit test key shared by the module (key generation is not what is tested here)."""
    return generate_paillier_secret(TEST_BITS, test_key=True)


@pytest.fixture(scope="module")
def tank():
    return quadruple_tank()


# --------------------------------------------------------------------------- plain projected gradient


@pytest.mark.parametrize("N", [5, 20])
def test_k_pg_reaches_the_box_qp_optimum_along_the_loop(tank, N):
    """K_pg iterations (a priori from ρ = 1 − μ/L) meet tol against Clarabel on the box-only QP."""
    dense = tank.dense(N)
    gm = gradient_map(dense, tank.u_min, tank.u_max)
    K = iterations_for_tolerance(gm, DEFAULT_TOLERANCE)
    box = np.vstack([np.eye(gm.n_vars), -np.eye(gm.n_vars)])
    qp = ClarabelQPSolver(dense.H, box, eps=1e-10)
    b = np.concatenate([gm.hi, -gm.lo])
    x, z0 = tank.x0.copy(), np.zeros(gm.n_vars)
    worst, worst_short = 0.0, 0.0
    for k in range(40):
        z = projected_gradient(gm, x, z0, K)
        ref = qp.solve(dense.linear_term(x), b)
        assert ref.ok
        worst = max(worst, float(np.linalg.norm(z - ref.x)))
        short = projected_gradient(gm, x, z0, 1)
        worst_short = max(worst_short, float(np.linalg.norm(short - ref.x)))
        x = tank.A @ x + tank.B @ (z[: tank.m] + tank.scenario.disturbance(k))
        z0 = shift_warm_start(z, tank.m)
    # Clarabel at eps=1e-10 on this well-conditioned box QP (κ(H) ≤ 7.2) is accurate to ~1e-9, so the
    # comparison can resolve tol = 1e-6; the a priori bound is the one the proxy states.
    assert worst <= DEFAULT_TOLERANCE + 1e-8
    assert worst_short > DEFAULT_TOLERANCE  # one iteration does not suffice: the check can fail


def test_iteration_count_follows_the_contraction_bound(tank):
    gm = gradient_map(tank.dense(20), tank.u_min, tank.u_max)
    K = iterations_for_tolerance(gm, 1e-6)
    diam = np.linalg.norm(gm.hi - gm.lo)
    assert gm.rho**K * diam <= 1e-6 < gm.rho ** (K - 1) * diam
    assert iterations_for_tolerance(gm, 1e-3) < K


def test_gradient_map_needs_a_finite_box(tank):
    with pytest.raises(ValueError, match="finite input bounds"):
        gradient_map(tank.dense(5), tank.u_min, np.array([np.inf, 1.0]))


# --------------------------------------------------------------------------- Paillier and encoding


def test_homomorphic_affine_equals_the_plaintext_product(secret):
    rng = np.random.default_rng(3)
    n = secret.public_n
    A = rng.integers(-(2**20), 2**20, size=(4, 6))
    A[1, 2] = 0
    A[3] = 0
    v = [int(t) for t in rng.integers(-(2**30), 2**30, size=6)]
    o = [int(t) for t in rng.integers(-(2**30), 2**30, size=4)]
    mat = np.empty(A.shape, dtype=object)
    mat[...] = [[int(t) for t in row] for row in A]
    cts = [gmpy2.mpz(c) for c in secret.encrypt_ints(v)]
    off = [gmpy2.mpz(c) for c in secret.encrypt_ints(o)]
    got = secret.decrypt_ints(homomorphic_affine(mat, cts, n, off))
    want = [sum(int(A[i, j]) * v[j] for j in range(6)) + o[i] for i in range(4)]
    assert got == want


def test_ciphertext_blobs_have_a_fixed_length_and_are_validated(secret):
    n = secret.public_n
    width = ciphertext_bytes(n)
    assert width == 2 * ((n.bit_length() + 7) // 8)
    cts = secret.encrypt_ints([1, -2, 3])
    blob = encode_ciphertexts(cts, n)
    assert len(blob) == 3 * width
    assert decode_ciphertexts(blob, n, 3) == cts
    with pytest.raises(CiphertextError, match="expected 3"):
        decode_ciphertexts(blob[:-1], n, 3)
    p = secret.secret_integers()[0]
    for bad in (0, p, n * n):  # zero, a non-unit (shares the factor p with n), out of range
        with pytest.raises(CiphertextError):
            decode_ciphertexts(encode_ciphertexts([cts[0], bad], n) if bad < n * n
                               else cts[0].to_bytes(width, "big") + b"\xff" * width, n, 2)


def test_one_encrypted_iteration_is_within_the_stated_quantisation_bound(tank, secret):
    """|v/s² − (Mz + Nx)| ≤ ε_it entrywise, for a coarse (f = 8) and the default (f = 32) scale."""
    gm = gradient_map(tank.dense(5), tank.u_min, tank.u_max)
    rng = np.random.default_rng(7)
    n = secret.public_n
    errors = {}
    for f in (8, 32):
        worst = 0.0
        for _ in range(5):
            z = rng.uniform(gm.lo, gm.hi)
            x = rng.uniform(-3, 3, size=gm.n_states)
            m_hat, n_hat = encode_matrix(gm.M, f), encode_matrix(gm.N, f)
            cz = [gmpy2.mpz(c) for c in secret.encrypt_ints(encode_vector(z, f))]
            cx = [gmpy2.mpz(c) for c in secret.encrypt_ints(encode_vector(x, f))]
            v = secret.decrypt_ints(homomorphic_affine(m_hat, cz, n, homomorphic_affine(n_hat, cx, n)))
            err = np.abs(decode_scaled(v, f) - (gm.M @ z + gm.N @ x)).max()
            assert err <= iteration_error_bound(gm, x, f)
            worst = max(worst, err)
        errors[f] = worst
    assert errors[8] > 1e3 * errors[32] > 0  # the error is real and shrinks with the scale


# --------------------------------------------------------------------------- closed loop


@pytest.mark.parametrize(("N", "steps"), [(5, 12), (20, 2)])
def test_encrypted_loop_equals_the_plain_pg_loop_within_the_bound(tank, secret, N, steps):
    res = encrypted_closed_loop(tank, N, steps, secret=secret)
    assert res.iterations == iterations_for_tolerance(gradient_map(tank.dense(N), tank.u_min, tank.u_max))
    assert np.all(res.step_gap <= res.step_bound)
    assert np.all(np.abs(res.u_enc - res.u_plain).max(axis=1) <= res.u_bound)
    assert np.all(np.linalg.norm(res.x_enc - res.x_plain, axis=1) <= res.x_bound)
    assert np.all(res.step_gap > 0)  # the encrypted path really is a different (quantised) computation
    assert np.all(res.u_enc <= tank.u_max) and np.all(res.u_enc >= tank.u_min)


def test_coarse_scale_separates_the_trajectories_but_stays_within_the_bound(tank, secret):
    res = encrypted_closed_loop(tank, 5, 8, secret=secret, frac_bits=8)
    gap = np.linalg.norm(res.x_enc - res.x_plain, axis=1)
    assert gap.max() > 1e-5
    assert np.all(gap <= res.x_bound)


def test_costs_are_counted_per_step(tank, secret):
    res = encrypted_closed_loop(tank, 5, 2, secret=secret)
    nm, width = 5 * tank.m, ciphertext_bytes(secret.public_n)
    assert np.all(res.bytes_per_step == (tank.n + 2 * nm * res.iterations) * width)
    assert res.bytes_per_iteration == 2 * nm * width
    assert np.all(res.proxy_ms > 0) and np.all(res.cloud_ms > 0)
    assert np.all(res.proxy_cpu_ms > 0) and np.all(res.cloud_cpu_ms > 0)


# --------------------------------------------------------------------------- key hygiene


def _forms(v: int) -> list[bytes]:
    size = (v.bit_length() + 7) // 8
    return [v.to_bytes(size, "big"), v.to_bytes(size, "little"), str(v).encode(), hex(v)[2:].encode()]


def test_the_key_never_reaches_the_cloud(tank, secret):
    proxy = EncryptedMPCProxy(tank, 5, secret=secret)
    proxy.wire.enabled = True
    cloud = EncryptedGradientCloud(proxy.problem())
    encrypted_closed_loop(tank, 5, 2, proxy=proxy, cloud=cloud)
    fields = proxy.problem().to_wire()
    problem_bytes = b"".join(v if isinstance(v, bytes) else str(v).encode() for v in fields.values())
    wire = b"".join(proxy.wire.blobs) + problem_bytes + pickle.dumps(proxy.problem())
    assert len(proxy.wire.blobs) == 2 * (1 + proxy.iterations)
    secrets_ = secret.secret_integers()
    for value in secrets_:
        for form in _forms(value):
            assert form not in wire
    # nothing the cloud object holds is a secret integer
    seen = set()

    def walk(obj: object) -> None:
        if id(obj) in seen:
            return
        seen.add(id(obj))
        if isinstance(obj, int | type(gmpy2.mpz(0))):
            assert int(obj) not in secrets_
        elif isinstance(obj, dict):
            for v in obj.values():
                walk(v)
        elif isinstance(obj, list | tuple):
            for v in obj:
                walk(v)
        elif isinstance(obj, np.ndarray) and obj.dtype == object:
            for v in obj.ravel():
                walk(v)
        elif hasattr(obj, "__dict__"):
            walk(vars(obj))

    walk(cloud)
    assert proxy.problem().n == secret.public_n  # the public key is n alone (g = n + 1)


def test_the_problem_round_trips_through_its_wire_form(tank, secret):
    problem = EncryptedMPCProxy(tank, 5, secret=secret).problem()
    back = EncryptedProblemData.from_wire(problem.to_wire())
    assert back.n == problem.n and back.iterations == problem.iterations and back.key_id == problem.key_id
    assert np.array_equal(back.m_hat, problem.m_hat) and np.array_equal(back.n_hat, problem.n_hat)
    broken = dict(problem.to_wire(), n_vars=problem.n_vars + 1)
    with pytest.raises(ValueError, match="inconsistent"):
        EncryptedProblemData.from_wire(broken)
    short = dict(problem.to_wire(), m_hat=problem.to_wire()["m_hat"][:-1])
    with pytest.raises(ValueError, match="coefficients"):
        EncryptedProblemData.from_wire(short)


def test_the_paillier_secret_refuses_every_serial_form(secret):
    for op in (pickle.dumps, copy.copy, copy.deepcopy):
        for obj in (secret, secret._private):  # the key pair and its private half (the CRT factors)
            with pytest.raises(KeySerialisationError):
                op(obj)
    assert "hidden" in repr(secret._private) and not hasattr(secret._private, "__dict__")
    text = repr(secret) + str(secret) + f"{secret}" + repr(secret._private)
    assert "hidden" in text
    for value in secret.secret_integers():
        assert str(value) not in text
    with pytest.raises(AttributeError):
        secret.bits = 1
    proxy = EncryptedMPCProxy(quadruple_tank(), 5, secret=secret)
    with pytest.raises(KeySerialisationError):
        pickle.dumps(proxy)


def test_short_keys_need_the_test_flag_and_overflow_is_refused(tank):
    with pytest.raises(ValueError, match="insecure"):
        generate_paillier_secret(1024)
    tiny = generate_paillier_secret(128, test_key=True)
    proxy = EncryptedMPCProxy(tank, 5, secret=tiny, frac_bits=64)
    cloud = EncryptedGradientCloud(proxy.problem())
    with pytest.raises(OverflowRiskError):
        proxy.solve(tank.x0, np.zeros(10), cloud.start_step, cloud.iterate)


def test_the_cloud_rejects_a_malformed_iterate(tank, secret):
    proxy = EncryptedMPCProxy(tank, 5, secret=secret)
    cloud = EncryptedGradientCloud(proxy.problem())
    with pytest.raises(RuntimeError, match="start_step"):
        cloud.iterate(b"")
    cloud.start_step(encode_ciphertexts(secret.encrypt_ints([0] * tank.n), secret.public_n))
    with pytest.raises(CiphertextError):
        cloud.iterate(b"\x00" * 7)
    assert cloud.counters.rejected == 1


def test_the_plaintext_matrices_reveal_the_model_to_theorem_4(tank, secret):
    """What the scheme does NOT hide: from M̂, N̂ (in the clear) Theorem 4 recovers A, hence spec(A).

    H/L = I − M and F/L = −Nᵀ; Theorem 4's relations Hᵀ_{ij} = (A^{−j}B)ᵀF_{1,i} are homogeneous, so the
    unknown factor 1/L does not matter. The error is set by the fixed-point scale 2^-32 (entries of M of
    size ≤ 1 quantised to 1.2e-10, amplified by the rank solves of the attack; observed ~5e-6 at N = 5).
    """
    from mpc_privacy_attack.attacks.dense import theorem4_HF

    problem = EncryptedMPCProxy(tank, 5, secret=secret).problem()
    s = 2.0**problem.frac_bits
    M = np.array(problem.m_hat, dtype=np.float64) / s
    Nmat = np.array(problem.n_hat, dtype=np.float64) / s
    res = theorem4_HF(np.eye(problem.n_vars) - M, -Nmat.T, problem.horizon, problem.n_inputs, rtol=1e-6)
    A_hat = res.estimates["A"]
    assert np.linalg.norm(A_hat - tank.A) / np.linalg.norm(tank.A) < 1e-4
    eig_hat = np.sort(np.linalg.eigvals(A_hat).real)
    assert np.allclose(eig_hat, np.sort(np.linalg.eigvals(tank.A).real), rtol=1e-4)


def test_the_event_driven_step_equals_the_synchronous_solve(tank, secret):
    """The node-facing EncryptedStep gives the same iterate as solve() for the same cloud answers."""
    proxy = EncryptedMPCProxy(tank, 5, secret=secret, iterations=4)
    cloud = EncryptedGradientCloud(proxy.problem())
    z0 = np.zeros(10)
    step = proxy.begin_step(tank.x0, z0)
    cloud.start_step(step.state_blob)
    blob, replies = step.iterate_blob, 0
    while blob is not None:
        blob = step.on_reply(cloud.iterate(blob))
        replies += 1
    assert replies == 4 and step.done
    with pytest.raises(RuntimeError, match="after the last"):
        step.on_reply(b"")
    ref = projected_gradient(proxy.gm, tank.x0, z0, 4)
    got = step.result()
    assert np.linalg.norm(got.z - ref) <= got.error_bound
    unfinished = proxy.begin_step(tank.x0, z0)
    with pytest.raises(RuntimeError, match="not finished"):
        unfinished.result()
    with pytest.raises(CiphertextError):
        unfinished.on_reply(b"\x01" * 3)


def test_a_2048_bit_smoke_step(tank):
    """One full step (K_pg iterations, N = 5) with the default 2048-bit modulus."""
    res = encrypted_closed_loop(tank, 5, 1)
    assert res.key_bits == 2048
    assert res.bytes_per_iteration == 2 * 10 * 512
    assert res.step_gap[0] <= res.step_bound[0]


# --------------------------------------------------------------------------- the Paillier back-end (tno)


def _tno_scheme(secret):
    """tno's own Paillier scheme on our key, built from λ = φ(n), μ = φ⁻¹ mod n as its key generation does."""
    from tno.mpc.encryption_schemes.paillier import Paillier, PaillierSecretKey

    _p, _q, _lam, phi, mu = secret.secret_integers()
    scheme = Paillier(secret.public_key, PaillierSecretKey(lambda_=phi, mu=mu, n=secret.public_n))
    scheme.remove_from_global_list()  # tno registers every scheme process-wide; keep the key out of it
    return scheme


@pytest.mark.filterwarnings("ignore::Warning:tno")
def test_our_crt_paillier_interoperates_with_tnos_reference_implementation(secret):
    """Our CRT encryption/decryption and tno's textbook Paillier open each other's ciphertexts."""
    import warnings

    from tno.mpc.encryption_schemes.paillier import PaillierCiphertext, PaillierPublicKey

    n = secret.public_n
    assert isinstance(secret.public_key, PaillierPublicKey)
    assert (secret.public_key.n, secret.public_key.g) == (n, n + 1)
    values = [0, 1, -1, 12345, -(2**200), n // 2, -(n // 2)]  # both ends of the centred range (−n/2, n/2]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # tno warns that it drew its randomness on the fly (by design here)
        scheme = _tno_scheme(secret)
        ours = secret.encrypt_ints(values)
        # tno decrypts with L(c^λ mod n²)·μ mod n, no CRT: an independent check of our encryption
        assert [scheme.decrypt(PaillierCiphertext(c, scheme), apply_encoding=False) % n for c in ours] \
            == [v % n for v in values]
        theirs = [int(scheme.encrypt(v % n, apply_encoding=False).get_value()) for v in values]
        assert secret.decrypt_ints(theirs) == values  # and of our CRT decryption
        scheme.shut_down()
        del scheme


def test_encryption_is_randomised_with_a_fresh_r(secret):
    """The same plaintext never gives the same ciphertext (Paillier is IND-CPA only with a fresh r each time)."""
    cts = secret.encrypt_ints([7] * 8)
    assert len(set(cts)) == 8
    assert secret.decrypt_ints(cts) == [7] * 8
    n = secret.public_n
    assert all(0 < c < n * n and gmpy2.gcd(c, n) == 1 for c in cts)


@pytest.mark.parametrize("bits", [128, 129, 512])
def test_key_generation_gives_the_requested_modulus(bits):
    key = generate_paillier_secret(bits, test_key=True)
    p, q, lam, phi, mu = key.secret_integers()
    assert key.public_n == p * q and key.public_n.bit_length() == key.bits == bits
    assert p != q and gmpy2.is_prime(p) and gmpy2.is_prime(q)
    assert gmpy2.gcd(key.public_n, phi) == 1  # the condition for g = n + 1
    assert phi * mu % key.public_n == 1 and phi % lam == 0


def test_key_generation_does_not_use_sympys_seedable_generator():
    """Our primes come from the OS CSPRNG: reseeding sympy's Mersenne Twister does not repeat a key.

    tno's own ``Paillier.generate_key_material`` (4.1.0) draws its primes with ``sympy.randprime``, so
    after the same ``sympy.core.random.seed`` it returns the same key: that is why keys.py draws them.
    If a later tno draws them from a CSPRNG, the last assertion fails and its key generation can be used.
    """
    import sympy.core.random
    from tno.mpc.encryption_schemes.paillier import Paillier

    try:
        sympy.core.random.seed(0)
        first = generate_paillier_secret(256, test_key=True).public_n
        sympy.core.random.seed(0)
        second = generate_paillier_secret(256, test_key=True).public_n
        assert first != second
        sympy.core.random.seed(0)
        tno_first = Paillier.generate_key_material(256)[0].n
        sympy.core.random.seed(0)
        assert Paillier.generate_key_material(256)[0].n == tno_first
    finally:
        sympy.core.random.seed(None)  # back to OS entropy for whatever runs next


def test_importing_the_keys_leaves_the_warning_printer_alone():
    """tno.mpc.encryption_schemes.utils replaces warnings.showwarning on import; keys.py restores it."""
    import subprocess
    import sys

    code = ("import warnings; before = warnings.showwarning; import mpc_privacy_plant.encrypted.keys; "
            "import tno.mpc.encryption_schemes.utils; assert warnings.showwarning is before, warnings.showwarning")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
