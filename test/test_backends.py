"""Solver backends: chosen by a setting or passed in, never patched into the controller.

Budgets are off (mpc.solve_budget_s = 0) so every outcome is deterministic; no
timing is asserted.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vhmpc_ros.core.backends import BACKENDS, IpoptBackend, SolverBackend, make_backend, register_backend
from vhmpc_ros.core.controller import FAST_PROFILE, REFERENCE_PROFILE, CommandSource, VhMpc
from vhmpc_ros.core.ocp import OcpSettings, WaypointOcp
from vhmpc_ros.core.params import Config, Mission, load_config

MISSION = Mission(np.array([[3.0, 0.0, 2.0]]), np.array([5.0, 2.0, 2.0]))


def _config(**mpc) -> Config:
    cfg = load_config()
    return dataclasses.replace(cfg, mpc=dataclasses.replace(cfg.mpc, **{"solve_budget_s": 0.0, **mpc}))


class CountingBackend(SolverBackend):
    """IPOPT, counting what the controller asks it to build."""

    name = "counting"

    def __init__(self) -> None:
        self.built: list[OcpSettings] = []

    def build(self, cfg: Config, settings: OcpSettings) -> WaypointOcp:
        self.built.append(settings)
        return IpoptBackend().build(cfg, settings)


def test_the_default_backend_is_ipopt_named_by_the_setting():
    ctrl = VhMpc(_config(), MISSION)
    assert isinstance(ctrl.backend, IpoptBackend) and ctrl.cfg.mpc.solver_backend == "ipopt"
    assert ctrl.cycle(0.0, np.zeros(12)).source is CommandSource.SOLVED


def test_an_unknown_backend_name_is_a_clear_error():
    with pytest.raises(ValueError, match="unknown solver backend 'nope'; known: .*ipopt"):
        VhMpc(_config(solver_backend="nope"))


def test_a_passed_in_backend_builds_every_nlp_once_per_window_shape():
    backend = CountingBackend()
    ctrl = VhMpc(_config(), MISSION, backend=backend)
    ctrl.prepare()
    # Two targets: the 2-phase window, cold and warm, then the last phase warm.
    assert sorted((s.n_phases, s.terminal, s.warm_start) for s in backend.built) == [
        (1, "rest", True),
        (2, "rest", False),
        (2, "rest", True),
    ]
    report = ctrl.cycle(0.0, np.zeros(12))
    assert report.source is CommandSource.SOLVED and report.n_phases == 2
    assert len(backend.built) == 3  # prepared: nothing built in flight


def test_a_registered_backend_is_selected_by_name():
    register_backend("counting", CountingBackend)
    try:
        ctrl = VhMpc(_config(solver_backend="counting"), MISSION)
        assert isinstance(ctrl.backend, CountingBackend)
        assert isinstance(make_backend("counting"), CountingBackend)
    finally:
        BACKENDS.pop("counting")


def test_the_profile_is_passed_in_and_reaches_the_nlp_settings():
    ctrl = VhMpc(_config(), MISSION, profile=REFERENCE_PROFILE)
    assert ctrl.profile is REFERENCE_PROFILE
    warm = ctrl.solver(2, "rest", warm=True).settings
    assert (warm.tol, warm.max_iter) == (REFERENCE_PROFILE.tol, REFERENCE_PROFILE.max_iter)
    fast = VhMpc(_config(), MISSION).solver(2, "rest", warm=True).settings
    assert (fast.tol, fast.acceptable_iter) == (FAST_PROFILE.tol, FAST_PROFILE.acceptable_iter)
    with pytest.raises(AttributeError):
        ctrl.profile = FAST_PROFILE  # fixed at construction: NLPs already built keep it


def test_every_backend_the_setting_offers_is_registered():
    from vhmpc_ros.core.params import SOLVER_BACKENDS

    assert set(SOLVER_BACKENDS) <= set(BACKENDS)


@pytest.fixture(scope="module")
def thesis_plans() -> dict:
    """Solve the thesis mission's OCP from rest with every shipped backend (N = 8 on every phase)."""
    from vhmpc_ros.core.params import SOLVER_BACKENDS

    cfg = load_config()
    targets = cfg.mission.targets()
    settings = OcpSettings.from_mpc(cfg.mpc, targets.shape[0], tol=1e-6, max_iter=400)
    plans = {}
    for name in SOLVER_BACKENDS:
        ocp = make_backend(name).build(cfg, settings)
        plans[name] = ocp.solve(np.zeros(12), targets[:-1], cfg.mission.final_state(), cfg.mpc.gamma)
    return plans


@pytest.mark.parametrize("name", ["fatrop"])
def test_each_backend_solves_the_thesis_mission_to_the_ipopt_plan(thesis_plans, name):
    ref, sol = thesis_plans["ipopt"], thesis_plans[name]
    assert ref.status.usable, ref.solver_status
    assert sol.trajectory is not None and sol.constraint_violation < 1e-6, sol.solver_status
    assert sol.cost == pytest.approx(ref.cost, rel=1e-5)
    np.testing.assert_allclose(sol.trajectory.durations_s, ref.trajectory.durations_s, atol=2e-3)
    np.testing.assert_allclose(sol.trajectory.states[:, :, 0:3], ref.trajectory.states[:, :, 0:3], atol=1e-2)
