"""Keys of the privacy mechanisms: distributions, invertibility, seeding, secrecy."""

from __future__ import annotations

import copy
import pickle

import numpy as np
import pytest

from mpc_privacy_plant.mechanisms.keys import (
    DenseKey,
    KeyGenerationError,
    KeySerialisationError,
    KeySpec,
    SeparateKey,
    key_spec,
    make_rng,
    random_full_column_rank,
    random_invertible,
    random_left_inverse,
    random_offset,
    random_permutation,
)


@pytest.mark.parametrize("size", [10, 100])
def test_paper_distribution_entries_and_condition(size: int) -> None:
    spec = key_spec("paper")
    rng = make_rng(1)
    R = random_invertible(size, spec, rng)
    r = random_offset(size, spec, rng)
    assert R.shape == (size, size) and r.shape == (size,)
    assert np.abs(R).max() <= 1e3 and np.abs(r).max() <= 1e3
    # Uniform on [−10³, 10³]: the largest |entry| of 100+ draws is close to 10³, the mean near 0.
    assert np.abs(R).max() > 900
    assert abs(R.mean()) < 1e3 * 4 / size  # 4 standard errors of the mean (σ = 10³/√3 per entry)
    assert np.linalg.cond(R) <= spec.max_cond


@pytest.mark.parametrize("kappa", [2.0, 10.0, 100.0])
def test_orthogonal_distribution_condition_bound(kappa: float) -> None:
    spec = KeySpec("orthogonal", scale=1.0, offset_scale=1.0, max_cond=kappa)
    rng = make_rng(2)
    for _ in range(5):
        R = random_invertible(60, spec, rng)
        # Singular values are built as exp(uniform(±½ log κ)); rounding adds O(1e−15).
        assert np.linalg.cond(R) <= kappa * (1 + 1e-12)
    sv = np.linalg.svd(R, compute_uv=False)
    assert sv.max() / sv.min() > 1.0  # not a scaled orthogonal matrix: the diagonal varies


def test_rejection_guarantees_condition_bound_or_raises() -> None:
    # A bound no uniform 6x6 draw meets: generation must fail loudly, not return a bad key.
    spec = KeySpec("paper", max_cond=1.01)
    with pytest.raises(KeyGenerationError, match="condition number"):
        random_invertible(6, spec, make_rng(3))


def test_full_column_rank_and_left_inverse() -> None:
    rng = make_rng(4)
    for dist in ("paper", "orthogonal"):
        T = random_full_column_rank(7, 4, key_spec(dist), rng)
        Tl = random_left_inverse(T, rng)
        # ‖TˡT − I‖ is rounding: cond(T) ≤ 10⁶ bounds it by about 1e6·1e−16·few.
        assert np.abs(Tl @ T - np.eye(4)).max() < 1e-8
        # A random left inverse is not the Moore–Penrose one (the kernel part is random).
        assert np.abs(Tl - np.linalg.pinv(T)).max() > 1e-6 * np.abs(Tl).max()
    with pytest.raises(KeyGenerationError):
        random_full_column_rank(3, 4, key_spec("paper"), rng)


def test_seed_reproducible_and_entropy_distinct() -> None:
    spec = key_spec("paper")
    a = random_invertible(20, spec, make_rng(7))
    b = random_invertible(20, spec, make_rng(7))
    assert np.array_equal(a, b)
    c = random_invertible(20, spec, make_rng())
    d = random_invertible(20, spec, make_rng())
    assert not np.array_equal(c, d)


def test_permutation_is_a_permutation() -> None:
    perm = random_permutation(50, make_rng(5))
    assert sorted(perm.tolist()) == list(range(50))
    assert not np.array_equal(perm, np.arange(50))


def test_unknown_distribution_is_rejected() -> None:
    with pytest.raises(KeyGenerationError, match="unknown key distribution"):
        key_spec("gaussian")  # type: ignore[arg-type]


def _dense_key() -> DenseKey:
    rng = make_rng(9)
    spec = key_spec("paper")
    return DenseKey(3, random_invertible(6, spec, rng), random_offset(6, spec, rng), random_permutation(8, rng))


def _separate_key() -> SeparateKey:
    rng = make_rng(10)
    spec = key_spec("paper")
    T = random_invertible(4, spec, rng)
    G = random_invertible(2, spec, rng)
    S = random_invertible(2, spec, rng)
    return SeparateKey(0, T=T, F=rng.uniform(-1e3, 1e3, (2, 4)), G=G, S=S, T_l=np.linalg.inv(T),
                       G_l=np.linalg.inv(G), S_l=np.linalg.inv(S), r1=np.ones(4), r2=np.ones(2),
                       r3=np.ones(2), d_u=np.ones(2), d_y=np.ones(2), c_u=np.ones(2), c_y=np.ones(2))


def _contains_entry(text: str, key: DenseKey | SeparateKey) -> bool:
    import re

    tokens = [float(t) for t in re.findall(r"[-+]?\d+\.\d+(?:[eE][-+]?\d+)?|[-+]?\d+[eE][-+]?\d+", text)]
    vals = key.entries()
    vals = vals[np.abs(vals) > 1e-3]
    return any(np.any(np.abs(vals - t) <= 1e-4 * np.abs(vals)) for t in tokens)


@pytest.mark.parametrize("make", [_dense_key, _separate_key])
def test_key_hides_values_and_refuses_serialisation(make) -> None:
    key = make()
    for text in (repr(key), str(key), f"{key}", f"{key!r:>10}"):
        assert "hidden" in text
        assert not _contains_entry(text, key)
    with pytest.raises(KeySerialisationError):
        pickle.dumps(key)
    with pytest.raises(KeySerialisationError):
        copy.copy(key)
    with pytest.raises(KeySerialisationError):
        copy.deepcopy(key)
    with pytest.raises(KeySerialisationError):
        key.__getstate__()
    with pytest.raises(TypeError):
        vars(key)
    with pytest.raises(AttributeError):
        key.epoch = 5  # type: ignore[misc]
    arr = key.R if isinstance(key, DenseKey) else key.T
    with pytest.raises(ValueError):
        arr[0, 0] = 1.0  # read-only arrays


def test_digest_distinguishes_keys() -> None:
    a, b = _dense_key(), _dense_key()
    assert a.digest() == b.digest()  # same seed, same key
    c = DenseKey(3, a.R * 1.0000001, a.r, a.perm)
    assert c.digest() != a.digest()
