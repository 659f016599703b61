"""The cloud's inference attacks (pure Python, no rclpy).

One function per result of the paper; each takes what the cloud sees plus the side knowledge
the result assumes and returns an :class:`AttackResult` or raises :class:`AttackRefused`.

=====================================  =========================================================
paper                                  function (module)
=====================================  =========================================================
Theorem 1 / Corollary 1 / Corollary 2  theorem1_separate, corollary1_affine, corollary2_lifted
Remarks "Polynomial form", "Structured  polynomial_input_remark, structured_noise_remark
noise"                                 (separate)
Lemma 1                                lemma1_markov (dense), ho_kalman (ho_kalman)
Theorem 2 / 3 (+ stream)               theorem2_full, theorem3_instances, Theorem3Stream (dense)
Theorem 4 / 5 (+ stream)               theorem4_HF, theorem5_instances, Theorem5Stream (dense);
                                       method="paper" (N → ∞) or "exact" (sharper, finite N)
Proposition 1                          proposition1_key (affine)
Theorem 6 (+ stream)                   theorem6_eigenvalues, Theorem6Stream (theorem6)
sets 𝒥 / 𝒥_t                           cost_uncertainty_set (cost_set)
metrics, Figure 3 zeros                eig_error, markov_error, zero_error, relative_error,
                                       similarity_residual, epsilon_Y, transmission_zeros_of
=====================================  =========================================================
"""

from .affine import proposition1_key
from .cost_set import cost_uncertainty_set
from .dense import (
    F_block,
    H_block,
    Theorem3Stream,
    Theorem5Stream,
    lemma1_markov,
    markov_from_G,
    row_slice,
    theorem2_full,
    theorem3_instances,
    theorem4_HF,
    theorem5_instances,
)
from .exact_spectrum import ExactSpectrumError, exact_spectrum_attack
from .ho_kalman import HoKalmanResult, block_hankel, ho_kalman
from .metrics import (
    eig_error,
    epsilon_Y,
    markov_error,
    match_values,
    relative_error,
    similarity_residual,
    transmission_zeros_of,
    unmatched_count,
    zero_error,
)
from .result import AttackRefused, AttackResult, gap_rank
from .separate import (
    corollary1_affine,
    corollary2_lifted,
    homogeneous_part,
    polynomial_input_remark,
    structured_noise_remark,
    theorem1_separate,
)
from .theorem6 import Theorem6Stream, theorem6_eigenvalues

__all__ = [
    "AttackRefused",
    "AttackResult",
    "ExactSpectrumError",
    "F_block",
    "H_block",
    "HoKalmanResult",
    "Theorem3Stream",
    "Theorem5Stream",
    "Theorem6Stream",
    "block_hankel",
    "corollary1_affine",
    "corollary2_lifted",
    "cost_uncertainty_set",
    "eig_error",
    "epsilon_Y",
    "exact_spectrum_attack",
    "gap_rank",
    "ho_kalman",
    "homogeneous_part",
    "lemma1_markov",
    "markov_error",
    "markov_from_G",
    "match_values",
    "polynomial_input_remark",
    "proposition1_key",
    "relative_error",
    "row_slice",
    "similarity_residual",
    "structured_noise_remark",
    "theorem1_separate",
    "theorem2_full",
    "theorem3_instances",
    "theorem4_HF",
    "theorem5_instances",
    "theorem6_eigenvalues",
    "transmission_zeros_of",
    "unmatched_count",
    "zero_error",
]
