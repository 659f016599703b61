"""What crosses the wire to the cloud: the one vocabulary of the protocol, as frozen dataclasses.

Everything the honest-but-curious cloud (Definition 1) may see, and everything it answers, is one
of these types; they hold nothing else (no key, no plant state, no seed):

=========================  ======================================================================
:class:`QPStructure`       dense form, once per key: ``H̃, G̃`` (eq:comp_trans), and ``F, W, O``
                           for the mechanisms that send the dense matrices (eq:LQ_merged, Thm 2)
:class:`QPInstance`        dense form, per step: ``f̃_k, ẽ_k`` or ``x₀`` (eq:gen_trans_param)
:class:`SeparateHandshake` separate form, once per key: the transformed model, cost and bounds
                           (Section 3, eq:lin_transformed … eq:non_tr_cost)
:class:`SeparateInstance`  separate form, per step: the transformed state ``x̃_k``
:class:`SeparateSolution`  the separate-form cloud MPC's optimiser ``(ũ, x̃)`` in transformed coordinates
:class:`CloudAnswer`       the cloud's answer to one instance (what ``QPSolution`` carries), with
                           one status enum :class:`AnswerStatus`
=========================  ======================================================================

Conventions. Every object carries its key epoch and the key's public identifier ``key_id``
(random, never derived from the key; 0: none given). A field "not sent" is ``None``, never an
empty array: the constructors turn empty optional arrays into ``None`` and every array into a
float64 ndarray, so an object built by a mechanism and the same object decoded from a message
(:mod:`mpc_privacy_cloud.ros.msg_convert`) are field-for-field equal. The dataclasses compare by
identity (``eq=False``: their fields are arrays).

Plain numpy only, no rclpy: the mechanisms, the cloud service and the attacks import this module
without ROS.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from mpc_privacy_cloud.errors import ProtocolError  # defined with the project's other errors
from mpc_privacy_cloud.qp.result import QPStatus

Array = NDArray[np.float64]

__all__ = [
    "AnswerStatus",
    "CloudAnswer",
    "CloudView",
    "ProtocolError",
    "QPInstance",
    "QPStructure",
    "SeparateHandshake",
    "SeparateInstance",
    "SeparateSolution",
    "cloud_qp_data",
]


class AnswerStatus(Enum):
    """Status of a :class:`CloudAnswer`: every :class:`~mpc_privacy_cloud.qp.QPStatus` of a solve,
    plus ``NO_STRUCTURE`` (an instance of a key whose structure the cloud does not hold).

    The values are those of ``QPStatus``; each member ``X`` is the ``QPSolution.STATUS_X`` constant
    on the wire (:func:`mpc_privacy_cloud.ros.msg_convert.answer_to_msg`).
    """

    SOLVED = "solved"
    ALMOST_SOLVED = "almost_solved"
    PRIMAL_INFEASIBLE = "primal_infeasible"
    DUAL_INFEASIBLE = "dual_infeasible"
    MAX_ITERATIONS = "max_iterations"
    MAX_TIME = "max_time"
    NUMERICAL_ERROR = "numerical_error"
    INVALID_INPUT = "invalid_input"
    NO_STRUCTURE = "no_structure"

    @property
    def ok(self) -> bool:
        """True when the answer's ``zeta`` is an (approximately) optimal solution."""
        return self in (AnswerStatus.SOLVED, AnswerStatus.ALMOST_SOLVED)

    @property
    def qp_status(self) -> QPStatus | None:
        """The solver outcome this status stands for (``None`` for ``NO_STRUCTURE``: no solve ran)."""
        return None if self is AnswerStatus.NO_STRUCTURE else QPStatus(self.value)

    @classmethod
    def of(cls, status: AnswerStatus | QPStatus) -> AnswerStatus:
        """The answer status of a solver outcome (``QPStatus.X`` → ``AnswerStatus.X``).

        Raises
        ------
        TypeError
            ``status`` is neither an ``AnswerStatus`` nor a ``QPStatus``.
        """
        if isinstance(status, AnswerStatus):
            return status
        if isinstance(status, QPStatus):
            return cls(status.value)
        raise TypeError(f"not a status: {status!r}")


def _vector(value: ArrayLike) -> Array:
    """``value`` as a 1-D float64 array (no copy when it already is one)."""
    return np.asarray(value, dtype=np.float64).reshape(-1)


def _optional_vector(value: ArrayLike | None) -> Array | None:
    """``value`` as a 1-D float64 array, ``None`` when absent or empty ("not sent")."""
    if value is None:
        return None
    arr = _vector(value)
    return arr if arr.size else None


def _matrix(value: ArrayLike) -> Array:
    """``value`` as a 2-D float64 array (no copy when it already is one)."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.ndim != 2:
        raise ProtocolError(f"expected a matrix, got shape {arr.shape}")
    return arr


def _optional_matrix(value: ArrayLike | None) -> Array | None:
    """``value`` as a 2-D float64 array, ``None`` when absent or without entries ("not sent")."""
    if value is None or not np.size(value):
        return None
    return _matrix(value)


def _set(obj: Any, name: str, value: object) -> None:
    """Assign a field of a frozen dataclass in ``__post_init__`` (normalisation only)."""
    object.__setattr__(obj, name, value)


@dataclass(frozen=True, eq=False)
class QPStructure:
    """What the cloud receives once per key epoch in the dense form (eq:comp_trans).

    Attributes
    ----------
    mechanism : str
        The mechanism's public name (Kerckhoffs: the cloud knows the scheme, not the key).
    epoch : int
        Key epoch (counts key renewals).
    horizon : int
        Prediction horizon ``N`` (public structure).
    H : ndarray, shape (nv, nv)
        ``H̃ = RᵀHR``, the cost Hessian.
    G : ndarray, shape (c, nv)
        ``G̃ = PGR`` (``c = 0`` without constraints).
    F : ndarray, shape (n, nv), optional
        ``F`` of eq:LQ_merged, only when the mechanism sends it (``dense_full``, ``send_F``).
    W : ndarray, shape (c,), optional
        ``W`` of eq:LQ_merged (``dense_full`` only; sent together with ``O``).
    O : ndarray, shape (c, n), optional
        ``O`` of eq:LQ_merged (``dense_full`` only).
    key_id : int
        Public identifier of the epoch's key (0: none given).
    """

    mechanism: str
    epoch: int
    horizon: int
    H: Array
    G: Array
    F: Array | None = None
    W: Array | None = None
    O: Array | None = None
    key_id: int = 0

    def __post_init__(self) -> None:
        H = _matrix(self.H)
        _set(self, "H", H)
        _set(self, "G", _matrix(self.G) if np.size(self.G) else np.zeros((0, H.shape[1])))
        _set(self, "F", _optional_matrix(self.F))
        _set(self, "W", _optional_vector(self.W))
        _set(self, "O", _optional_matrix(self.O))
        _set(self, "epoch", int(self.epoch))
        _set(self, "horizon", int(self.horizon))
        _set(self, "key_id", int(self.key_id))

    @property
    def n_variables(self) -> int:
        """Number of decision variables ``nv``."""
        return int(self.H.shape[0])

    @property
    def n_constraints(self) -> int:
        """Number of inequality rows ``c``."""
        return int(self.G.shape[0])


@dataclass(frozen=True, eq=False)
class QPInstance:
    """What the cloud receives per MPC step in the dense form (eq:gen_trans_param).

    Attributes
    ----------
    index : int
        Instance index (the plant step ``k``).
    epoch : int
        Key epoch of the structure it belongs to.
    f : ndarray, shape (nv,), optional
        ``f̃_k`` (or ``Fᵀx₀``); ``None`` when the structure carries ``F`` and ``x0`` is sent.
    e : ndarray, shape (c,), optional
        ``ẽ_k``; ``None`` for ``dense_full`` (the cloud forms ``W + Ox₀``) or without constraints.
    x0 : ndarray, shape (n,), optional
        The state, where the mechanism reveals it (``dense_full``, ``send_F``).
    key_id : int
        Identifier of the key (and structure) it belongs to.
    """

    index: int
    epoch: int
    f: Array | None = None
    e: Array | None = None
    x0: Array | None = None
    key_id: int = 0

    def __post_init__(self) -> None:
        for name in ("f", "e", "x0"):
            _set(self, name, _optional_vector(getattr(self, name)))
        for name in ("index", "epoch", "key_id"):
            _set(self, name, int(getattr(self, name)))


def cloud_qp_data(structure: QPStructure, instance: QPInstance) -> tuple[Array, Array, Array, Array]:
    """The QP ``(H, q, G, b)`` the cloud solves, built from cloud-visible data only.

    ``q = f`` or ``Fᵀx₀``; ``b = e`` or ``W + Ox₀`` (eq:LQ_merged / eq:comp_trans); ``b`` is empty
    for a structure without constraints.

    Raises
    ------
    ProtocolError
        The instance belongs to another epoch or key, or lacks the data the structure needs.
    """
    if structure.epoch != instance.epoch:
        raise ProtocolError(
            f"instance {instance.index} belongs to epoch {instance.epoch}, structure is epoch {structure.epoch}"
        )
    if structure.key_id != instance.key_id:
        raise ProtocolError(
            f"instance {instance.index} belongs to key {instance.key_id:016x}, structure to key {structure.key_id:016x}"
        )
    if instance.f is not None:
        q = instance.f
    elif structure.F is not None and instance.x0 is not None:
        q = structure.F.T @ instance.x0
    else:
        raise ProtocolError("instance carries neither f nor x0 with a structure F")
    if instance.e is not None:
        b = instance.e
    elif structure.W is not None and structure.O is not None and instance.x0 is not None:
        b = structure.W + structure.O @ instance.x0
    elif structure.n_constraints == 0:
        b = np.zeros(0)
    else:
        raise ProtocolError("instance carries no right-hand side and the structure no (W, O)")
    return structure.H, q, structure.G, b


@dataclass(frozen=True, eq=False)
class SeparateHandshake:
    """The transformed problem the cloud receives once per key epoch in the separate form (Section 3).

    Dynamics ``x̃⁺ = Ãx̃ + B̃ũ + E_z Z(x̃) + c_x``, outputs ``ỹ = C̃x̃ + c_y``; stage cost
    ``ψᵀMψ`` with ``ψ = [x̃; ũ; Z(x̃); 1]``, terminal cost ``[x̃; 1]ᵀP[x̃; 1]``; bounds
    ``lo ≤ Ex x̃ + Eu ũ + EZ Z(x̃) + e0 ≤ hi`` (k = 0 … N−1) and ``y_lo ≤ Cy x̃ + cy0 ≤ y_hi``
    (k = 1 … N) (eq:lin_transformed, eq:aff_tr_system, eq:sys_T_high, eq:non_tr_system and the
    costs eq:mod_cost, eq:aff_tr_cost, eq:cost_T_high, eq:non_tr_cost).

    Shapes (``n̄, m̄, p̄`` transformed dimensions, ``z`` monomials of degree 2 … ``degree``,
    ``q`` input-bound rows, ``r`` output-bound rows): ``A (n̄, n̄)``, ``B (n̄, m̄)``, ``C (p̄, n̄)``,
    ``c_x (n̄,)``, ``c_y (p̄,)``, ``E_z (n̄, z)``, ``M (n̄+m̄+z+1,)²``, ``P (n̄+1,)²``, ``Ex (q, n̄)``,
    ``Eu (q, m̄)``, ``EZ (q, z)``, ``e0, lo, hi (q,)``, ``Cy (r, n̄)``, ``cy0, y_lo, y_hi (r,)``.
    ``horizon`` is the prediction horizon ``N``; ``key_id`` the key's public identifier (0: none).
    """

    mechanism: str
    epoch: int
    degree: int
    horizon: int
    A: Array
    B: Array
    C: Array
    c_x: Array
    c_y: Array
    E_z: Array
    M: Array
    P: Array
    Ex: Array
    Eu: Array
    EZ: Array
    e0: Array
    lo: Array
    hi: Array
    Cy: Array
    cy0: Array
    y_lo: Array
    y_hi: Array
    key_id: int = 0

    #: The matrix fields, in message order.
    MATRICES = ("A", "B", "C", "E_z", "M", "P", "Ex", "Eu", "EZ", "Cy")
    #: The vector fields, in message order.
    VECTORS = ("c_x", "c_y", "e0", "lo", "hi", "cy0", "y_lo", "y_hi")

    def __post_init__(self) -> None:
        for name in self.MATRICES:
            _set(self, name, _matrix(getattr(self, name)))
        for name in self.VECTORS:
            _set(self, name, _vector(getattr(self, name)))
        for name in ("epoch", "degree", "horizon", "key_id"):
            _set(self, name, int(getattr(self, name)))

    @property
    def n(self) -> int:
        """Transformed state dimension ``n̄``."""
        return int(self.A.shape[0])

    @property
    def m(self) -> int:
        """Transformed input dimension ``m̄``."""
        return int(self.B.shape[1])

    @property
    def z(self) -> int:
        """Number of monomials in ``Z(x̃)``."""
        return int(self.E_z.shape[1])


@dataclass(frozen=True, eq=False)
class SeparateInstance:
    """Per-step data of the separate form: the transformed state ``x̃_k`` ``(n̄,)`` of instance
    ``index`` (key epoch ``epoch``, key ``key_id``). On the wire it travels in ``QPInstance.x0``."""

    index: int
    epoch: int
    x_tilde: Array
    key_id: int = 0

    def __post_init__(self) -> None:
        _set(self, "x_tilde", _vector(self.x_tilde))
        for name in ("index", "epoch", "key_id"):
            _set(self, name, int(getattr(self, name)))


@dataclass(frozen=True, eq=False)
class SeparateSolution:
    """The separate-form cloud MPC's optimiser of eq:classic_mpc_cons in transformed coordinates.

    Attributes
    ----------
    index, epoch, key_id : int
        The instance answered, its key epoch and key identifier.
    u_tilde : ndarray, shape (N, m̄)
        The transformed input sequence ``ũ_0 … ũ_{N−1}``.
    x_tilde : ndarray, shape (N+1, n̄)
        The predicted transformed states ``x̃_0 … x̃_N``.
    status : QPStatus
        The solver's outcome.
    solve_time : float
        Seconds of the solve (refinement included).
    duals : ndarray
        Multipliers of the cloud's dense QP ``G_c v ≤ e_c(x̃_a)`` (empty when not computed).
    certified : bool
        Whether the cloud's refinement certified ``(v, duals)`` (issue 15).
    refine_time : float
        Seconds of the refinement.
    """

    index: int
    epoch: int
    u_tilde: Array
    x_tilde: Array
    status: QPStatus
    solve_time: float
    key_id: int = 0
    duals: Array = field(default_factory=lambda: np.zeros(0))
    certified: bool = False
    refine_time: float = 0.0


@dataclass(frozen=True, eq=False)
class CloudAnswer:
    """The cloud's answer to one instance (what ``QPSolution`` carries).

    Attributes
    ----------
    instance : int
        The instance answered.
    key_epoch : int
        The key epoch of the structure used.
    status : AnswerStatus
        One status for every outcome (a ``QPStatus`` given here is converted by :meth:`AnswerStatus.of`).
    zeta : ndarray
        ``ζ*`` (dense form) or ``ũ_0 … ũ_{N−1}`` row-major (separate form); empty unless ``ok``.
    states : ndarray
        Separate form: ``x̃_0 … x̃_N`` row-major; empty otherwise.
    duals : ndarray
        Multipliers of ``G̃ζ ≤ ẽ`` (separate form: of the cloud's own MPC); empty when not given.
    key_id : int
        The instance's key identifier, echoed.
    message, objective, iterations, solve_time, primal_residual, dual_residual, solver
        As the ``QPSolution`` fields of the same names.
    certified : bool
        The cloud's own KKT certificate of ``(zeta, duals)`` on the transformed QP (not sent).
    refine_time : float
        Seconds of the refinement, included in ``solve_time`` (not sent).
    """

    instance: int
    key_epoch: int
    status: AnswerStatus
    zeta: Array = field(default_factory=lambda: np.zeros(0))
    message: str = ""
    objective: float = float("nan")
    iterations: int = 0
    solve_time: float = 0.0
    primal_residual: float = float("nan")
    dual_residual: float = float("nan")
    solver: str = "clarabel"
    states: Array = field(default_factory=lambda: np.zeros(0))
    key_id: int = 0
    duals: Array = field(default_factory=lambda: np.zeros(0))
    certified: bool = False
    refine_time: float = 0.0

    def __post_init__(self) -> None:
        _set(self, "status", AnswerStatus.of(self.status))
        for name in ("zeta", "states", "duals"):
            _set(self, name, _vector(getattr(self, name)))
        for name in ("instance", "key_epoch", "key_id"):
            _set(self, name, int(getattr(self, name)))

    @property
    def ok(self) -> bool:
        """True when ``zeta`` is a usable optimum."""
        return self.status.ok


#: Anything the cloud sees or sends (what the eavesdropper and the recorders take).
CloudView = QPStructure | QPInstance | SeparateHandshake | CloudAnswer
