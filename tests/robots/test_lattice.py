"""The gait lattice on a real LocalCluster of two worker processes (coarse sub-lattices only)."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("distributed")  # the sweep extra
pytest.importorskip("pyarrow")

from prefopt.cli import app
from prefopt.exceptions import InputDataError
from prefopt.robots import ExoskeletonUtility, GaitParameters
from prefopt.robots.gait_parameters import GAIT_GRID_SIZES, grid_values, indices_to_normalized
from prefopt.robots.lattice import (
    INDEX_COLUMNS,
    evaluate_block,
    lattice_indices,
    lattice_optimum,
    run_lattice,
)

LEVELS = (3, 2, 2, 1, 1, 2)  # 24 gaits


@pytest.fixture(scope="session")
def client():
    """Two worker processes, one thread each (spawned: safe under any ``__main__``)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2, processes=True, threads_per_worker=1, dashboard_address=None
        ) as cluster,
        Client(cluster) as c,
    ):
        yield c


@pytest.fixture(scope="session")
def coarse(client, tmp_path_factory):
    path = tmp_path_factory.mktemp("lattice") / "coarse.parquet"
    report = run_lattice(path, levels=LEVELS, block_size=5, client=client)
    return path, report


def test_whole_lattice_is_every_grid_gait_once_in_c_order():
    k = lattice_indices()
    assert k.shape == (162_000, 6)
    flat = np.ravel_multi_index(tuple(k.T), GAIT_GRID_SIZES)
    assert np.array_equal(flat, np.arange(162_000))


def test_lattice_file_equals_direct_evaluation_of_every_gait(coarse, evaluator):
    path, report = coarse
    assert (report.gaits, report.blocks, report.workers) == (24, 5, 2)
    table = pd.read_parquet(path)
    assert table["gait"].is_monotonic_increasing and table["gait"].is_unique
    local = evaluate_block(lattice_indices(LEVELS))
    pd.testing.assert_frame_equal(table, local, check_exact=True)
    row = table.iloc[7]
    key = torch.tensor([[int(row[c]) for c in INDEX_COLUMNS]])
    direct = evaluator.evaluate(GaitParameters.from_tensor(grid_values(key)[0]))
    for name, value in direct.metrics().items():  # whatever metrics the evaluation gives
        assert row[name] == pytest.approx(value, rel=1e-12, abs=1e-12)
    for name, value in direct.margins.items():
        assert row[f"margin_{name}"] == pytest.approx(value, rel=1e-12, abs=1e-12)
    assert bool(row["feasible"]) == direct.feasible


def test_subject_optimum_from_a_lattice_is_the_best_of_its_gaits_and_says_so(coarse):
    path, _ = coarse
    subject = ExoskeletonUtility(seed=4)
    x_star, u_star = subject.optimum(lattice_file=path)
    assert subject.optimum_source == f"lattice {path} (24 of 162000 gaits)"
    keys = [tuple(int(v) for v in k) for k in lattice_indices(LEVELS)]
    brute = max(keys, key=subject._exact)  # the subject's utility, gait by gait
    assert u_star == pytest.approx(subject._exact(brute), rel=0, abs=1e-12)
    assert torch.equal(x_star, indices_to_normalized(torch.tensor(brute)))
    x_all, u_all, _ = lattice_optimum(subject, path, exhaustive=True)
    assert torch.equal(x_all, x_star) and u_all == u_star


def test_lattice_optimum_leaves_the_subject_caches_as_they_were(coarse):
    path, _ = coarse
    subject = ExoskeletonUtility(seed=1)
    before = (dict(subject._cache), dict(subject._physics_cache))
    lattice_optimum(subject, path)
    assert (subject._cache, subject._physics_cache) == before


def test_bad_lattice_input(tmp_path):
    with pytest.raises(InputDataError, match="6 integer levels"):
        lattice_indices((3, 3, 2))
    with pytest.raises(InputDataError, match="no lattice file"):
        lattice_optimum(ExoskeletonUtility(seed=0), tmp_path / "missing.parquet")
    pd.DataFrame({"a": [1]}).to_parquet(tmp_path / "other.parquet")
    with pytest.raises(InputDataError, match="not a gait lattice"):
        lattice_optimum(ExoskeletonUtility(seed=0), tmp_path / "other.parquet")
    with pytest.raises(InputDataError, match="grid indices"):
        evaluate_block(np.zeros((2, 5), dtype=int))


def test_gait_lattice_command(client, tmp_path):
    out = tmp_path / "lattice.parquet"
    address = client.scheduler.address
    args = ["gait", "lattice", "--out", str(out), "--levels", "2,1,1,1,1,1", "--scheduler", address]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    assert "2 gaits" in result.output and "gaits/s per worker" in result.output
    assert len(pd.read_parquet(out)) == 2
    bad = CliRunner().invoke(app, ["gait", "lattice", "--out", str(out), "--levels", "2,x"])
    assert bad.exit_code == 2 and "--levels must be 6 integers" in bad.output


def test_subject_optimum_without_a_lattice_says_it_is_a_hill_climb():
    subject = ExoskeletonUtility(seed=4)
    assert subject.optimum_source is None
    _, u_star = subject.optimum(coarse_levels=(2, 2, 1, 1, 1, 1), top_k=2)
    assert subject.optimum_source == "hill_climb"
    assert np.isfinite(u_star)


def test_a_lattice_file_without_a_margin_the_subject_reads_is_refused(coarse, tmp_path):
    path, _ = coarse
    stale = tmp_path / "stale.parquet"
    pd.read_parquet(path).drop(columns="margin_foot_gap").to_parquet(stale)
    with pytest.raises(InputDataError, match="write it again"):
        lattice_optimum(ExoskeletonUtility(seed=0), stale)


def test_screened_utilities_of_a_lattice_file_equal_the_subject_utility(coarse):
    from prefopt.robots.lattice import _screen

    path, _ = coarse
    table = pd.read_parquet(path)
    subject = ExoskeletonUtility(seed=3)
    k = torch.as_tensor(table[list(INDEX_COLUMNS)].to_numpy(copy=True))
    exact = subject(indices_to_normalized(k)).numpy()
    np.testing.assert_allclose(_screen(subject, table), exact, rtol=1e-10, atol=1e-10)
