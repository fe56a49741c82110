"""Benchmark ``eval``: lvio and evo give the same numbers on the 20k-pose input, lvio faster."""

from __future__ import annotations

import pytest
from lvio.tools.bench import BenchContext, run_benchmarks


@pytest.mark.slow
def test_eval_benchmark_agrees_with_evo_and_is_faster(tmp_path):
    pytest.importorskip("evo")
    res = run_benchmarks(["eval"], BenchContext(workdir=tmp_path, quick=True))
    rows = {r["name"]: r for r in res["benchmarks"]["eval"]["measures"]}
    own = rows["lvio APE+RPE 20k"]
    assert own["extra"]["poses"] == 20_000
    assert own["extra"]["rel_diff_ape_rmse_vs_evo"] < 1e-9 and own["extra"]["rel_diff_rpe_rmse_vs_evo"] < 1e-9
    assert own["ratio_vs_peer"] > 1.0 and rows["lvio read+APE+RPE 20k"]["ratio_vs_peer"] > 1.0
