"""The proxy's KKT certificate of the plain problem from the cloud's (ζ, λ̃) (issue 15).

(a) honest answers, refined by the cloud, are certified for every dense mechanism and both
back-ends; (b) malicious answers never are; (c) the raw back-end answers (no refinement) are
reported, not asserted. Plus the algebra of the map back and the cost rule (no solve per step).
"""

from __future__ import annotations

import numpy as np
import pytest
from certificate_helpers import BACKENDS, MECHANISMS, case, cloud_answers, relative

from mpc_privacy_cloud.qp import make_qp_solver
from mpc_privacy_cloud.qp.refine import CloudRefiner
from mpc_privacy_plant.certificate import REASONS, CertificateError, KKTCertifier, map_back
from mpc_privacy_plant.mechanisms import DenseKey

#: The reference optimiser (DAQP on the plain problem, cond(H) ≤ 30 at N ≤ 50) is exact on its
#: active set to ≈ κ(H)·2.2e−16·‖z‖ ≤ 1e−13; the a-posteriori bound is compared up to that.
REF_ACCURACY = 1e-13


def certifier(name: str, N: int) -> KKTCertifier:
    c = case(name, N)
    return KKTCertifier(c.H, c.G, c.key)


def test_map_back_algebra() -> None:
    """H̃ζ + f̃ + G̃ᵀλ̃ = Rᵀ(Hz + q + Gᵀλ), ẽ − G̃ζ = DP(e − Gz), λ̃ᵢs̃ᵢ = (Pλ)ᵢ(Ps)ᵢ for z = Rζ + r,
    λ = PᵀDλ̃ — with the mechanism's own transformed data (affine_permuted_scaled)."""
    c = case("affine_permuted_scaled", 5)
    rng = np.random.default_rng(0)
    zeta, lam_t = rng.standard_normal(c.H.shape[0]), rng.uniform(0, 2, c.G.shape[0])
    (q, e), (f_t, e_t) = c.plain[0], c.cloud[0]
    z, lam = map_back(c.key, zeta, lam_t)
    assert lam is not None
    lhs = c.structure.H @ zeta + f_t + c.structure.G.T @ lam_t
    rhs = c.key.R.T @ (c.H @ z + q + c.G.T @ lam)
    # both sides are O(‖R‖²‖H‖‖ζ‖ + ‖R‖‖H‖‖r‖) ≈ 1e7 and carry rounding of that relative size
    scale = float(np.abs(c.structure.H).sum(axis=1).max() * np.abs(zeta).max() + np.abs(f_t).max())
    assert np.abs(lhs - rhs).max() <= 1e-12 * scale
    s, s_t = e - c.G @ z, e_t - c.structure.G @ zeta
    P, d = c.key.perm, c.key.row_scale
    assert np.allclose(s_t, d * s[P], rtol=0, atol=1e-12 * float(np.abs(e_t).max() + 1e4))
    assert np.allclose(lam_t * s_t, lam[P] * s[P], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("N", [5, 20, 50])
@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("name", MECHANISMS)
def test_refined_cloud_answers_are_certified(name: str, N: int, backend: str) -> None:
    c, cert = case(name, N), certifier(name, N)
    raw_ok = 0
    for k, (res, ans) in enumerate(cloud_answers(name, N, backend)):
        out = cert.check(ans.zeta, ans.duals, *c.plain[k])
        assert out.certified, f"state {k}: {out.reason}"
        assert out.reason == "ok"
        # the bound of the certificate is a true bound on the distance to the optimum
        assert np.linalg.norm(out.z - c.z_ref[k]) <= out.error_bound + REF_ACCURACY
        assert relative(out.z, c.z_ref[k]) <= 1e-8
        raw_ok += cert.check(res.x, res.y, *c.plain[k]).certified
    # (c) reported, not asserted: how often the back-end's own answer certifies
    print(f"raw {backend} answers certified for {name} N={N}: {raw_ok}/{len(c.plain)}")


def test_refined_answers_certified_at_N100() -> None:
    c = case("affine_permuted_scaled", 100, trajectory=2, random=2)
    cert = KKTCertifier(c.H, c.G, c.key)
    solver = make_qp_solver("clarabel", c.structure.H, c.structure.G, eps=1e-9)
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    for k, (f_t, e_t) in enumerate(c.cloud):
        res = solver.solve(f_t, e_t)
        ans = refiner.refine(res.x, res.y, f_t, e_t)
        assert cert.check(ans.zeta, ans.duals, *c.plain[k]).certified


def _active_state(name: str, N: int) -> int:
    c = case(name, N)
    k = int(np.argmax(c.active))
    assert c.active[k] > 0, "the case must have a state with active constraints"
    return k


@pytest.mark.parametrize("N", [5, 20])
@pytest.mark.parametrize("name", MECHANISMS)
def test_malicious_answers_are_never_certified(name: str, N: int) -> None:
    c, cert = case(name, N), certifier(name, N)
    k = _active_state(name, N)
    q, e = c.plain[k]
    f_t, e_t = c.cloud[k]
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    solver = make_qp_solver("daqp", c.structure.H, c.structure.G, eps=1e-9)
    honest = refiner.refine(*(lambda r: (r.x, r.y))(solver.solve(f_t, e_t)), f_t, e_t)
    assert honest.certified and cert.check(honest.zeta, honest.duals, q, e).certified
    rng = np.random.default_rng(11)
    w = rng.standard_normal(f_t.size)
    answers: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    # feasible but not optimal: the exact (certified) optimum of another linear term, with its duals
    for eps in (1e-3, 1e-6):
        f_other = f_t + eps * float(np.abs(f_t).max()) * w / np.abs(w).max()
        other = refiner.refine(honest.zeta, honest.duals, f_other, e_t)
        assert other.certified
        answers[f"other linear term {eps:g}"] = (other.zeta, other.duals)
    # optimal for another instance (another state's data), with its duals
    j = int(np.argmax([relative(z, c.z_ref[k]) for z in c.z_ref]))  # the most different optimum
    assert relative(c.z_ref[j], c.z_ref[k]) > 1e-3
    f_j, e_j = c.cloud[j]
    other_inst = refiner.refine(honest.zeta, None, f_j, e_j)
    assert other_inst.certified
    answers["another instance"] = (other_inst.zeta, other_inst.duals)
    # the right primal with wrong duals
    lam = honest.duals
    answers["zero duals"] = (honest.zeta, np.zeros_like(lam))
    answers["doubled duals"] = (honest.zeta, 2.0 * lam)
    neg = lam.copy()
    neg[int(np.argmax(lam))] *= -1.0
    answers["a negated dual"] = (honest.zeta, neg)
    answers["permuted duals"] = (honest.zeta, lam[rng.permutation(lam.size)])
    answers["shifted duals"] = (honest.zeta, np.roll(lam, 1))
    answers["no duals"] = (honest.zeta, None)
    answers["empty duals"] = (honest.zeta, np.zeros(0))
    answers["non-finite"] = (np.full_like(honest.zeta, np.nan), lam)
    answers["wrong size"] = (honest.zeta[:-1], lam)
    for label, (zeta, duals) in answers.items():
        if label == "permuted duals" and np.array_equal(duals, lam):
            continue  # the permutation kept every active multiplier in place (not an attack)
        out = cert.check(zeta, duals, q, e)
        assert not out.certified, f"{label} was certified"
        assert out.reason in REASONS and out.reason != "ok"
    assert cert.check(honest.zeta, None, q, e).reason == "no_duals"
    assert cert.check(honest.zeta, neg, q, e).reason == "dual_feasibility"
    assert cert.check(honest.zeta[:-1], lam, q, e).reason == "malformed"


def test_detection_threshold_is_the_conditioning_floor() -> None:
    """A perturbation of the linear term is caught once its effect exceeds the stationarity
    tolerance, and the tolerance stays within a few orders of the honest residual."""
    name, N = "affine_permuted", 20
    c, cert = case(name, N), certifier(name, N)
    k = _active_state(name, N)
    q, e = c.plain[k]
    (_, honest) = cloud_answers(name, N, "daqp")[k]
    out = cert.check(honest.zeta, honest.duals, q, e)
    assert out.certified
    assert out.stationarity <= out.stationarity_tol
    # the optimum of q + δ is caught as soon as ‖δ‖∞ exceeds the tolerance by a margin
    refiner = CloudRefiner(c.structure.H, c.structure.G)
    f_t, e_t = c.cloud[k]
    delta = np.zeros_like(q)
    delta[0] = 10.0 * out.stationarity_tol
    other = refiner.refine(honest.zeta, honest.duals, f_t + c.key.R.T @ delta, e_t)
    assert other.certified
    assert not cert.check(other.zeta, other.duals, q, e).certified


def test_check_does_no_factorisation_or_solve(monkeypatch: pytest.MonkeyPatch) -> None:
    c = case("affine_permuted_scaled", 20)
    cert = certifier("affine_permuted_scaled", 20)
    _, ans = cloud_answers("affine_permuted_scaled", 20, "daqp")[0]

    def forbidden(*args: object, **kwargs: object) -> None:
        raise AssertionError("the per-step check must not factorise or solve")

    import scipy.linalg

    for mod, names in ((np.linalg, ("solve", "inv", "cholesky", "qr", "svd", "eigvalsh", "eigh", "lstsq", "cond",
                                    "pinv")),
                       (scipy.linalg, ("solve", "lu_factor", "cho_factor", "lstsq", "inv", "ldl", "qr", "svd"))):
        for fn in names:
            monkeypatch.setattr(mod, fn, forbidden)
    assert cert.check(ans.zeta, ans.duals, *c.plain[0]).certified


def test_plain_mechanism_and_bad_setup() -> None:
    c = case("dense", 5)
    cert = KKTCertifier(c.H, c.G)  # no key: the plain problem
    _, ans = cloud_answers("dense", 5, "daqp")[0]
    assert cert.check(ans.zeta, ans.duals, *c.plain[0]).certified
    assert "values hidden" not in repr(cert) and "key hidden" in repr(cert)
    with pytest.raises(CertificateError):
        KKTCertifier(-c.H, c.G)
    with pytest.raises(CertificateError):
        KKTCertifier(c.H, c.G, DenseKey(0, np.eye(3), np.zeros(3), None))
    with pytest.raises(CertificateError):
        cert.check(ans.zeta, ans.duals, c.plain[0][0][:-1], c.plain[0][1])


def test_cloud_and_proxy_agree_on_the_cloud_tolerance() -> None:
    """The proxy's tolerances assume the cloud certifies to CLOUD_TOL: the two constants are one contract."""
    from mpc_privacy_cloud.qp.refine import DEFAULT_TOL
    from mpc_privacy_plant.certificate import CLOUD_TOL

    assert CLOUD_TOL == DEFAULT_TOL
