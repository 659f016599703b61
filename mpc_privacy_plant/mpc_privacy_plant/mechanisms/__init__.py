"""The proxy's privacy-mechanism library (pure Python, no rclpy).

``make_mechanism(name, model, N, ...)`` builds any mechanism of the design table:

* dense form (:mod:`.dense`): ``plain``, ``dense``, ``dense_full``, ``permuted``,
  ``dense_permuted``, ``affine``, ``affine_permuted``, ``affine_permuted_rekeyed``,
  ``affine_permuted_scaled``, ``affine_permuted_scaled_rekeyed``;
* separate form (:mod:`.separate`): ``separate``, ``separate_affine``, ``separate_lifted``,
  ``separate_rekeyed``, ``separate_lifted_rekeyed``, ``polynomial``, ``structured_noise``.

Keys (:mod:`.keys`) come from OS entropy unless a seed is given; every key epoch gets a public
identifier from OS entropy in any case (:func:`new_key_id`, :mod:`.epochs`); the KKT polish
(:mod:`.refine`) makes the recovered plan exact in floating point.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Any

from mpc_privacy_plant.errors import MechanismError  # defined with the project's other errors
from mpc_privacy_plant.mechanisms.dense import (
    DENSE_VARIANTS,
    DenseMechanism,
    DenseMechanismError,
    Recovered,
    UnknownInstanceError,
    relative_error,
)
from mpc_privacy_plant.mechanisms.epochs import new_key_id
from mpc_privacy_plant.mechanisms.keys import DenseKey, DistributionName, KeySpec, SeparateKey, key_spec
from mpc_privacy_plant.mechanisms.refine import KKTPolisher, RefineResult
from mpc_privacy_plant.mechanisms.separate import SEPARATE_VARIANTS, SeparateMechanism, SeparateMechanismError

__all__ = [
    "DENSE_VARIANTS",
    "MECHANISMS",
    "SEPARATE_VARIANTS",
    "DenseKey",
    "DenseMechanism",
    "DenseMechanismError",
    "KKTPolisher",
    "KeySpec",
    "MechanismError",
    "Recovered",
    "RefineResult",
    "SeparateKey",
    "SeparateMechanism",
    "SeparateMechanismError",
    "UnknownInstanceError",
    "key_spec",
    "make_mechanism",
    "new_key_id",
    "relative_error",
]

Mechanism = DenseMechanism | SeparateMechanism


def _dense_factory(name: str) -> Callable[..., DenseMechanism]:
    def build(model: Any, N: int, **options: Any) -> DenseMechanism:
        return DenseMechanism(name, model.dense(N), **options)

    return build


def _separate_factory(name: str) -> Callable[..., SeparateMechanism]:
    def build(model: Any, N: int, **options: Any) -> SeparateMechanism:
        return SeparateMechanism(name, model, N, **options)

    return build


#: Mechanism name -> factory ``(model, N, **options) -> mechanism``.
MECHANISMS: dict[str, Callable[..., Mechanism]] = {
    **{name: _dense_factory(name) for name in DENSE_VARIANTS},
    **{name: _separate_factory(name) for name in SEPARATE_VARIANTS},
}


def make_mechanism(name: str, model: Any, N: int, *, distribution: DistributionName | KeySpec = "paper",
                   seed: int | None = None, rekey_every: int | None = None, **options: Any) -> Mechanism:
    """Build mechanism ``name`` for a PlantModel ``model`` and horizon ``N``.

    ``distribution``: ``"paper"`` (entries uniform in [−10³, 10³]) or ``"orthogonal"``
    (``Q·diag(s)``, cond ≤ 10), or a :class:`KeySpec`. ``seed``: ``None`` draws keys from OS
    entropy. ``rekey_every``: renew the key every that many instances. Other ``options`` go
    to the mechanism class (dense: ``send_F``, ``constrained``, ``refine``; separate: ``lift``,
    ``degree``, ``block_diagonal``, ``refine``, ``rho_margin``).
    """
    if name not in MECHANISMS:
        raise MechanismError(f"unknown mechanism {name!r}; known: {sorted(MECHANISMS)}")
    cls = SeparateMechanism if name in SEPARATE_VARIANTS else DenseMechanism
    accepted = inspect.signature(cls).parameters
    unknown = sorted(set(options) - set(accepted))
    if unknown:  # checked before the call: a TypeError from inside the constructor is a bug and propagates
        raise MechanismError(f"mechanism {name!r}: unexpected option(s) {', '.join(unknown)}")
    return MECHANISMS[name](model, N, spec=key_spec(distribution), seed=seed, rekey_every=rekey_every, **options)
