"""Errors with one root (issue 13 item 5).

Every error class of the three packages derives from :class:`MpcPrivacyError`; callers catch the
project's errors, so a numpy ``ValueError`` of a shape slip inside a back-end, the refinement or a
mechanism is a bug that propagates instead of becoming an ``INVALID_INPUT`` answer, a fallback to
another back-end or a rejected plan.
"""

from __future__ import annotations

import ast
import importlib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import mpc_privacy_cloud.service as service_module
from mpc_privacy_cloud.errors import MpcPrivacyError, QPError, StructureError
from mpc_privacy_cloud.protocol import QPInstance, QPStructure
from mpc_privacy_cloud.qp import make_qp_solver
from mpc_privacy_cloud.service import CloudService
from mpc_privacy_plant.errors import PlantError
from mpc_privacy_plant.models import load_model
from mpc_privacy_plant.proxy_core import SOURCE_MPC, ProxyCore

ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("mpc_privacy_cloud", "mpc_privacy_plant", "mpc_privacy_attack")
SHAPE_SLIP = "operands could not be broadcast together with shapes (4,) (5,)"


def _exception_classes() -> list[tuple[str, str]]:
    """``(module, class)`` of every class in the packages' sources whose base names an exception."""
    found = []
    for package in PACKAGES:
        for path in sorted((ROOT / package / package).rglob("*.py")):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                if not isinstance(node, ast.ClassDef):
                    continue
                bases = [ast.unparse(b) for b in node.bases]
                if any(b.endswith(("Error", "Exception", "Refused")) for b in bases):
                    module = ".".join(path.relative_to(ROOT / package).with_suffix("").parts)
                    found.append((module.removesuffix(".__init__"), node.name))
    return found


CLASSES = _exception_classes()


def test_the_scan_finds_the_project_errors() -> None:
    names = {name for _, name in CLASSES}
    assert {"StructureError", "QPInputError", "DenseMechanismError", "AttackRefused", "ParameterError",
            "ExactSpectrumError"} <= names
    assert len(CLASSES) >= 30


@pytest.mark.parametrize(("module", "name"), CLASSES, ids=[f"{m}.{n}" for m, n in CLASSES])
def test_every_project_error_derives_from_the_root(module: str, name: str) -> None:
    cls = getattr(importlib.import_module(module), name)
    assert issubclass(cls, MpcPrivacyError), f"{module}.{name} bases {cls.__mro__[1:]}"


def test_a_project_error_is_caught_as_the_root() -> None:
    with pytest.raises(MpcPrivacyError):
        CloudService().set_structure(0, np.diag([1.0, -1.0]), np.eye(2))
    with pytest.raises(QPError):
        make_qp_solver("no_such_back_end", np.eye(2), np.eye(2))
    with pytest.raises(PlantError):
        ProxyCore(load_model(), 5, "no_such_mechanism")
    # and the historical built-in bases are kept for the callers written against them
    with pytest.raises(ValueError):
        CloudService().set_structure(0, np.ones((2, 3)), np.zeros((0, 3)))


# -- a shape slip is a bug, not a refusal --------------------------------------------------------------
def _slip(*_: Any, **__: Any) -> Any:
    raise ValueError(SHAPE_SLIP)


def _cloud(backend: str = "clarabel") -> CloudService:
    cloud = CloudService(backend=backend)
    cloud.set_structure(0, np.eye(2), np.vstack([np.eye(2), -np.eye(2)]), key_id=7)
    return cloud


def test_a_shape_slip_in_the_back_end_is_not_an_invalid_input_answer(monkeypatch: pytest.MonkeyPatch) -> None:
    cloud = _cloud()
    assert cloud.solve(0, 0, np.ones(2), np.ones(4), key_id=7).ok
    held = cloud._held[7]
    monkeypatch.setattr(held.solver, "solve", _slip)
    with pytest.raises(ValueError, match="broadcast"):
        cloud.solve(1, 0, np.ones(2), np.ones(4), key_id=7)


def test_a_shape_slip_in_the_refinement_is_not_counted_as_a_refusal(monkeypatch: pytest.MonkeyPatch) -> None:
    cloud = _cloud()
    held = cloud._held[7]
    assert held.refiner is not None
    monkeypatch.setattr(held.refiner, "refine", _slip)
    with pytest.raises(ValueError, match="broadcast"):
        cloud.solve(1, 0, np.ones(2), np.ones(4), key_id=7)
    assert not cloud.refine_errors


@pytest.mark.parametrize("backend", ["clarabel", "daqp"])
def test_a_shape_slip_while_building_the_solver_is_not_a_structure_refusal(
        monkeypatch: pytest.MonkeyPatch, backend: str) -> None:
    cloud = CloudService(backend=backend)
    monkeypatch.setattr(service_module, "make_qp_solver", _slip)
    with pytest.raises(ValueError, match="broadcast") as info:
        cloud.set_structure(0, np.eye(2), np.eye(2))
    assert not isinstance(info.value, StructureError)  # and no fallback from DAQP to Clarabel either
    assert not cloud.ready


def test_a_shape_slip_in_the_mechanism_is_not_a_rejected_plan(monkeypatch: pytest.MonkeyPatch) -> None:
    model = load_model()
    core = ProxyCore(model, 5, "affine_permuted", seed=3, local_polish=True)
    structure, instance = core.request(0, model.x0, now=0.0)
    assert isinstance(structure, QPStructure) and isinstance(instance, QPInstance)
    cloud = CloudService()
    cloud.set_structure(structure.epoch, structure.H, structure.G, key_id=structure.key_id)
    answer = cloud.solve(instance.index, instance.epoch, instance.f, instance.e, key_id=instance.key_id)
    assert answer.ok
    monkeypatch.setattr(core.mechanism, "recover", _slip)
    with pytest.raises(ValueError, match="broadcast"):
        core.answer(0, answer.zeta, duals=answer.duals)
    assert not core.counters.rejections
    # the project's own refusal still is a rejection (a plan of the wrong size), not an exception
    monkeypatch.undo()
    structure, instance = core.request(1, model.x0, now=0.0)
    decision = core.answer(1, np.zeros(3))
    assert decision.source != SOURCE_MPC and core.counters.rejections


def test_a_type_error_inside_a_mechanism_is_not_an_option_refusal(monkeypatch: pytest.MonkeyPatch) -> None:
    from mpc_privacy_plant.errors import MechanismError
    from mpc_privacy_plant.mechanisms import MECHANISMS, make_mechanism

    model = load_model()
    with pytest.raises(MechanismError, match=r"unexpected option.*lift"):  # dense mechanisms take no lift
        make_mechanism("affine", model, 5, lift=(2, 1, 1))

    def broken(*_: Any, **__: Any) -> Any:
        raise TypeError("unsupported operand type(s) for +: 'NoneType' and 'float'")

    monkeypatch.setitem(MECHANISMS, "affine", broken)
    with pytest.raises(TypeError, match="NoneType") as info:
        make_mechanism("affine", model, 5)
    assert not isinstance(info.value, MechanismError)
