"""The benchmark's plumbing: a capped run of one baseline writes a complete bench.json.

Only the structure is checked; no timing is asserted (the numbers are the
benchmark's to report).
"""

from __future__ import annotations

import io
import json

import pytest

from bench.ablate import parse_variant
from bench.run_bench import run, table


def test_a_capped_baseline_run_writes_every_field(tmp_path):
    record = run(tmp_path, ("naive",), cycles=3, log=io.StringIO())
    assert json.loads((tmp_path / "bench.json").read_text()) == record
    m = record["methods"]["naive"]
    for key in ("median", "p95", "p99", "max"):
        assert m["solve_ms"][key] > 0
        assert m["solve_ms_with_cold"][key] >= 0
    # Three cycles flown: the first solve is the cold one, two cycle solves remain.
    assert len(m["cold_solve_ms"]) == 1 and m["solves"] == 3
    assert m["peak_rss_mb"] > 50 and m["cpu_steal_s"] >= 0
    assert {"cpu_model", "cores", "casadi", "load_average_start", "load_average_end"} <= set(
        record["machine"]
    )
    assert "| naive |" in table(record)
    assert len(m["solve_ms_samples"]) == 2  # the two cycle solves, for the figures beside bench.json
    assert record["figures"] == ["solve_times.png", "ratios.png"]
    assert all((tmp_path / name).stat().st_size > 10_000 for name in record["figures"])


def test_ablation_variants_parse_into_profile_overrides():
    assert parse_variant("shipped:") == ("shipped", {})
    name, over = parse_variant("x:carry_iterates=0,max_iter=9,rescue_violation=0.5")
    assert name == "x" and over == {"carry_iterates": False, "max_iter": 9, "rescue_violation": 0.5}
    with pytest.raises(ValueError, match="not a SolverProfile field"):
        parse_variant("bad:no_such_field=1")
    # Solver options go after the profile's own: IPOPT's by name, nlpsol's without the prefix.
    name, over = parse_variant("o:ipopt.mu_init=1e-5,ipopt.nlp_scaling_method=none,nlp.jit=true,max_iter=9")
    assert over["max_iter"] == 9
    added = (("ipopt.mu_init", 1e-5), ("ipopt.nlp_scaling_method", "none"), ("jit", True))
    assert over["extra_options"][-3:] == added
    # MPC settings go to cfg.mpc, by their field names.
    assert parse_variant("b:mpc.next_target_box_m=0.1,max_iter=9") == (
        "b",
        {"max_iter": 9, "mpc": {"next_target_box_m": 0.1}},
    )
    with pytest.raises(ValueError, match="'no_such' is not a field of cfg.mpc"):
        parse_variant("bad:mpc.no_such=1")


def test_the_length_sweep_writes_its_json_and_figure(tmp_path):
    from bench.length_sweep import run as sweep

    record = sweep(tmp_path, (2,), reference_max=2, budget_s=0.0, log=io.StringIO())
    assert json.loads((tmp_path / "length_sweep.json").read_text()) == record
    assert (tmp_path / "length_sweep.png").stat().st_size > 0
    (row,) = record["lengths"]
    assert row["success"] and row["waypoints"] == 2 and row["nlps"] >= 2
    assert 0.0 <= row["stopped_pct"] <= 100.0 and row["peak_rss_mb"] > 50
    # The window equals the whole mission here, so the converged reference flies it too.
    assert row["flight_time_vs_reference"] is not None
