"""bench/figures.py: the figures beside bench.json, from samples or from percentiles only."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from matplotlib.image import imread

from bench.figures import main, write_figures

RESULTS = Path(__file__).resolve().parents[1] / "bench" / "results"


def synthetic_record(seed: int = 4) -> dict:
    rng = np.random.default_rng(seed)
    methods = {}
    for name, scale_ms in (("vhmpc", 5.0), ("naive", 400.0)):
        samples = rng.lognormal(np.log(scale_ms), 0.4, size=200)
        q = np.percentile(samples, [50, 95, 99, 100])
        methods[name] = {
            "solve_ms": dict(zip(("median", "p95", "p99", "max"), q.tolist(), strict=True)),
            "solve_ms_samples": samples.tolist(),
        }
    methods["rockit"] = {"error": "worker exited with status 1"}
    return {"methods": methods, "ratios": {"naive_over_vhmpc_median": 80.0, "flight_time_vs_reference": 1.01}}


def test_figures_from_samples_are_drawn(tmp_path: Path) -> None:
    paths = write_figures(synthetic_record(), tmp_path)
    assert [p.name for p in paths] == ["solve_times.png", "ratios.png"]
    for path in paths:
        image = imread(path)
        assert image.shape[0] > 300 and image.shape[1] > 600
        assert np.std(image[..., :3]) > 0.05  # something was drawn, not a blank canvas


def test_stored_results_without_samples_draw_their_percentiles(tmp_path: Path) -> None:
    path = next(p for p in sorted(RESULTS.glob("*.json")) if "methods" in json.loads(p.read_text()))
    assert all("solve_ms_samples" not in m for m in json.loads(path.read_text())["methods"].values())
    assert main([str(path), "--out", str(tmp_path)]) == 0
    assert (tmp_path / "solve_times.png").stat().st_size > 10_000
    assert (tmp_path / "ratios.png").stat().st_size > 10_000
