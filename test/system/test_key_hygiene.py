"""Key hygiene of a whole recorded session: no key entry, in binary or decimal form, and not the
seed, appears in the bag, the session's outputs or anything logged (issue 7)."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import TEST_DOMAIN_ID

from mpc_privacy_attack.studies.analyze import analyze_bag
from mpc_privacy_attack.system.session import SessionConfig, run_session

pytestmark = pytest.mark.ros

SEED = 987_654_321_987  # a seed whose decimal form is unmistakable


def _binary_forms(values: np.ndarray) -> list[bytes]:
    """Little- and big-endian float64 bytes of each entry (how CDR and numpy would store it)."""
    return [struct.pack("<d", v) for v in values] + [struct.pack(">d", v) for v in values]


def _decimal_forms(values: np.ndarray, digits: tuple[int, ...]) -> list[bytes]:
    forms = set()
    for v in values:
        forms.add(repr(float(v)))
        for d in digits:
            forms.add(f"{v:.{d}g}")
    return [f.encode() for f in forms]


def _files(*roots: Path, since: float) -> list[Path]:
    out = []
    for root in roots:
        if root.is_file():
            out.append(root)
        elif root.is_dir():
            out += [p for p in root.rglob("*") if p.is_file() and p.stat().st_mtime >= since - 1]
    return out


def test_no_key_material_leaves_the_proxy(tmp_path, capfd):
    import rclpy.logging

    from mpc_privacy_plant.models import load_model

    model = load_model()
    keys: list[np.ndarray] = []
    reprs: list[str] = []

    def grab(nodes):
        mech = nodes["proxy"].core.mechanism
        reprs.append(repr(mech))
        for epoch in mech._epochs.values():  # the test alone looks inside the key store
            keys.append(epoch.key.entries())
            reprs.append(repr(epoch.key))

    start = time.time()
    config = SessionConfig(mechanism="affine_permuted_rekeyed", rekey_every=20, horizon=5, steps=60,
                           seed=SEED, domain_id=TEST_DOMAIN_ID, progress=False)
    summary = run_session(config, tmp_path / "s", observer=grab)
    assert summary["callback_errors"] == {}
    analyze_bag(tmp_path / "s" / "bag", tmp_path / "a", truth=model, figures=False)
    captured = capfd.readouterr()
    entries = np.concatenate(keys)
    assert entries.size > 3 * 10 * 10, "the proxy used three epochs of (R, r) at N = 5"

    # Every file the session wrote: bag (mcap + metadata), summary, analysis; and the ROS log files.
    files = _files(tmp_path, Path(rclpy.logging.get_logging_directory()), since=start)
    assert any(p.suffix == ".mcap" for p in files)
    text_blobs = [captured.out.encode(), captured.err.encode()] + [r.encode() for r in reprs]
    # By Proposition 1 the input-constraint rows of G̃ = PGR are ±rows of R: the mechanism itself
    # publishes R (that is the paper's point, and what the attacks exploit). The hygiene claim is
    # that nothing *else* carries key material, so the published G̃ arrays are cut out first.
    from mpc_privacy_attack.bag import read_session

    published = [s.G.astype("<f8").tobytes() for s in read_session(tmp_path / "s" / "bag").structures]
    assert len(published) == 3
    binary_blobs = []
    for p in files:
        blob = p.read_bytes()
        for g in published:
            blob = blob.replace(g, b"")
        binary_blobs.append(blob)

    binary = _binary_forms(entries)
    # Decimal forms with >= 8 significant digits cannot occur by chance in a few hundred kB;
    # in text (logs, reprs) 6 digits are already unmistakable for entries of order 1e2–1e3.
    decimal_bag = _decimal_forms(entries, (8, 10, 12))
    decimal_text = _decimal_forms(entries, (6, 8, 10, 12))
    seed_forms = [str(SEED).encode(), hex(SEED).encode()]
    for blob in binary_blobs:
        for needle in binary + decimal_bag + seed_forms:
            assert needle not in blob, "key material found in a file written by the session"
    for blob in text_blobs:
        for needle in decimal_text + seed_forms:
            assert needle not in blob, "key material found in logged or printed text"
