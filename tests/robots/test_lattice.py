"""The gait lattice on a real LocalCluster of two worker processes (coarse sub-lattices only).

Every test caches under its own tmp folder (``PREFOPT_CACHE_DIR``), never in the
user's cache.
"""

from __future__ import annotations

import warnings

import numpy as np
import pandas as pd
import pytest
import torch
from typer.testing import CliRunner

pytest.importorskip("distributed")  # the sweep extra
pytest.importorskip("pyarrow")

from prefopt.cli import app
from prefopt.exceptions import InputDataError
from prefopt.robots import ExoskeletonUtility, GaitEvaluator, GaitParameters, build_exoskeleton
from prefopt.robots import user as user_module
from prefopt.robots.gait_parameters import GAIT_GRID_SIZES, grid_values, indices_to_normalized
from prefopt.robots.lattice import (
    INDEX_COLUMNS,
    evaluate_block,
    lattice_indices,
    lattice_optimum,
    run_lattice,
)
from prefopt.robots.lattice_cache import (
    LatticeCacheWarning,
    LatticeFileError,
    LatticePhysics,
    default_lattice_path,
    read_lattice,
    write_lattice,
)

LEVELS = (3, 2, 2, 1, 1, 2)  # 24 gaits
SMALL = (2, 2, 1, 1, 1, 1)  # 4 gaits
TINY = (2, 1, 1, 1, 1, 1)  # 2 gaits
CLIMB = {"coarse_levels": (2, 2, 1, 1, 1, 1), "top_k": 2}  # a quick hill-climb


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    """A fresh cache folder per test, and the one-time warning not yet given."""
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(user_module, "_WARNED", set())
    return tmp_path / "cache"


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
    assert subject.optimum_source == f"lattice {path} (exact best of 24 of 162000 gaits)"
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
    with pytest.warns(LatticeCacheWarning, match=r"prefopt gait lattice`"):
        _, u_star = subject.optimum(**CLIMB)
    assert subject.optimum_source == "hill_climb"
    assert np.isfinite(u_star)


def test_a_lattice_file_without_a_margin_the_subject_reads_is_refused(coarse, tmp_path):
    path, _ = coarse
    physics = LatticePhysics.from_evaluator()
    stale = tmp_path / "stale.parquet"
    write_lattice(pd.read_parquet(path).drop(columns="margin_foot_gap"), stale, physics, LEVELS)
    with pytest.raises(LatticeFileError, match=r"missing \['margin_foot_gap'\].*write it again"):
        lattice_optimum(ExoskeletonUtility(seed=0), stale)
    pd.read_parquet(path).to_parquet(stale)  # the same rows without their key
    with pytest.raises(LatticeFileError, match="stores no lattice key"):
        lattice_optimum(ExoskeletonUtility(seed=0), stale)


def test_screened_utilities_of_a_lattice_file_equal_the_subject_utility(coarse):
    from prefopt.robots.lattice import _screen

    path, _ = coarse
    table = pd.read_parquet(path)
    subject = ExoskeletonUtility(seed=3)
    k = torch.as_tensor(table[list(INDEX_COLUMNS)].to_numpy(copy=True))
    exact = subject(indices_to_normalized(k)).numpy()
    np.testing.assert_allclose(_screen(subject, table), exact, rtol=1e-10, atol=1e-10)


def _brute(subject: ExoskeletonUtility, levels) -> tuple[tuple[int, ...], float]:
    """The best gait of a sub-lattice, scored gait by gait by the subject."""
    keys = [tuple(int(v) for v in k) for k in lattice_indices(levels)]
    best = max(keys, key=subject._exact)
    return best, subject._exact(best)


def test_default_cache_round_trip_and_auto_optimum_uses_it(client, cache):
    report = run_lattice(levels=SMALL, block_size=3, client=client)
    path = default_lattice_path(levels=SMALL)
    assert report.path == path and path.parent == cache and path.is_file()
    for seed in (2, 5):  # one file serves every seeded subject of the same physics
        subject = ExoskeletonUtility(seed=seed)
        with warnings.catch_warnings():
            warnings.simplefilter("error", LatticeCacheWarning)
            best = subject.optimum(lattice_levels=SMALL)
        assert best.source == f"lattice {path} (exact best of 4 of 162000 gaits)"
        assert subject.optimum_source == best.source
        key, u = _brute(subject, SMALL)
        assert best.utility == pytest.approx(u, rel=0, abs=1e-12)
        assert torch.equal(best.x, indices_to_normalized(torch.tensor(key)))
        # the same as the explicit file, and the hill-climb is still there when asked
        assert subject.optimum(lattice_file=path).utility == best.utility
        assert subject.optimum(method="hill_climb", **CLIMB).source == "hill_climb"


def test_same_key_gives_the_same_file(client, tmp_path):
    a = run_lattice(tmp_path / "a.parquet", levels=SMALL, block_size=1, client=client).path
    b = run_lattice(tmp_path / "b.parquet", levels=SMALL, block_size=4, client=client).path
    pd.testing.assert_frame_equal(pd.read_parquet(a), pd.read_parquet(b), check_exact=True)
    assert a.read_bytes() == b.read_bytes()


def test_auto_falls_back_to_the_hill_climb_with_a_one_time_warning(cache):
    subject = ExoskeletonUtility(seed=3)
    with pytest.warns(LatticeCacheWarning, match="prefopt gait lattice --levels 2,1,1,1,1,1") as w:
        first = subject.optimum(lattice_levels=TINY, **CLIMB)
    assert len(w) == 1 and str(cache) in str(w[0].message)
    assert first.source == "hill_climb"
    with warnings.catch_warnings():
        warnings.simplefilter("error", LatticeCacheWarning)
        again = subject.optimum(lattice_levels=TINY, **CLIMB)
    assert again.source == "hill_climb" and again.utility == first.utility
    assert torch.equal(again.x, first.x)


def test_a_stale_cache_is_ignored_with_a_warning_and_an_explicit_one_refused(client, monkeypatch):
    from prefopt.robots import lattice_cache

    old = run_lattice(levels=TINY, client=client).path
    monkeypatch.setattr(lattice_cache, "PHYSICS_REVISION", lattice_cache.PHYSICS_REVISION + 1)
    new = default_lattice_path(levels=TINY)
    assert new != old  # the revision names the file: the old one is not found
    new.write_bytes(old.read_bytes())  # and a stale file at the new name is not used
    subject = ExoskeletonUtility(seed=1)
    with pytest.warns(LatticeCacheWarning, match="ignoring the cached gait lattice"):
        assert subject.optimum(lattice_levels=TINY, **CLIMB).source == "hill_climb"
    with pytest.raises(LatticeFileError, match=r"other physics.*'revision'"):
        subject.optimum(lattice_file=old)


def test_exact_computes_and_caches_the_lattice_of_the_subject_physics(cache):
    evaluator = GaitEvaluator(build_exoskeleton(), push_off=0.3)
    subject = ExoskeletonUtility(seed=6, evaluator=evaluator)
    with pytest.warns(LatticeCacheWarning, match=r"method='exact'\) \(the subject's evaluator"):
        subject.optimum(lattice_levels=TINY, **CLIMB)
    best = subject.optimum(method="exact", lattice_levels=TINY, workers=1)
    physics = LatticePhysics.from_evaluator(evaluator)
    path = default_lattice_path(physics, TINY)
    assert best.source == f"lattice {path} (exact best of 2 of 162000 gaits)"
    # the workers rebuilt the subject's evaluator: the same rows as in-process
    local = evaluate_block(lattice_indices(TINY), physics)
    pd.testing.assert_frame_equal(read_lattice(path, physics), local, check_exact=True)
    assert best.utility == pytest.approx(_brute(subject, TINY)[1], rel=0, abs=1e-12)
    # the default physics' subjects neither see nor accept it
    with pytest.raises(LatticeFileError, match="other physics"):
        ExoskeletonUtility(seed=6).optimum(lattice_file=path)
    again = subject.optimum(lattice_levels=TINY)  # auto: now from the cache
    assert again.source == best.source and again.utility == best.utility


def test_bad_optimum_methods():
    subject = ExoskeletonUtility(seed=0)
    with pytest.raises(InputDataError, match="method must be one of"):
        subject.optimum(method="grid")
    with pytest.raises(InputDataError, match="lattice_file gives the exact optimum"):
        subject.optimum(method="hill_climb", lattice_file="x.parquet")
    with pytest.raises(InputDataError, match="6 integer levels"):
        subject.optimum(lattice_levels=(2, 2))
    with pytest.raises(InputDataError, match="6 integer levels"):
        subject.optimum(lattice_levels=3)
    for method in (None, 3, np.array(["auto", "exact"])):
        with pytest.raises(InputDataError, match="method must be one of"):
            subject.optimum(method=method)
    for top_k in (0, -1, 2.5):
        with pytest.raises(InputDataError, match="top_k"):
            subject.optimum(method="hill_climb", top_k=top_k)
    for levels in (3, (2.5, 2, 2, 2, 2, 2), "222222"):
        with pytest.raises(InputDataError, match="6 integer coarse_levels"):
            subject.optimum(method="hill_climb", coarse_levels=levels)
    with pytest.raises(InputDataError, match="lattice_file as a path"):
        subject.optimum(lattice_file=3)
    for workers in (0, "2", 1.5):
        with pytest.raises(InputDataError, match="workers must be an integer"):
            subject.optimum(method="exact", lattice_levels=TINY, workers=workers)


def test_gait_lattice_writes_the_default_cache_and_where_says_so(client, cache):
    runner = CliRunner()
    where = ["gait", "lattice", "--where", "--levels", "2,1,1,1,1,1"]
    path = default_lattice_path(levels=TINY)
    before = runner.invoke(app, where)
    assert before.exit_code == 0, before.output
    assert str(path) in before.output and "does not exist" in before.output
    args = ["gait", "lattice", "--levels", "2,1,1,1,1,1", "--scheduler", client.scheduler.address]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    assert f"wrote {path}: 2 gaits" in result.output
    after = runner.invoke(app, where)
    assert after.exit_code == 0 and "exists (2 gaits" in after.output
    write_lattice(pd.read_parquet(path).iloc[:1], path, LatticePhysics.from_evaluator(), TINY)
    stale = runner.invoke(app, where)
    assert stale.exit_code == 0 and "exists but is not used" in stale.output
    bad = runner.invoke(app, [*where, "--out", "x.parquet"])
    assert bad.exit_code == 2 and "drop --out" in bad.output


def test_gait_lattice_with_an_unusable_cache_folder_exits_2_with_a_message(tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(blocker))
    runner = CliRunner()
    where = runner.invoke(app, ["gait", "lattice", "--where", "--levels", "2,1,1,1,1,1"])
    assert where.exit_code == 0, where.output
    assert "cannot hold it" in where.output and "PREFOPT_CACHE_DIR" in where.output
    run = runner.invoke(app, ["gait", "lattice", "--levels", "2,1,1,1,1,1", "--workers", "1"])
    assert run.exit_code == 2 and isinstance(run.exception, SystemExit)  # no traceback
    assert "is not a folder; set PREFOPT_CACHE_DIR" in run.output
    with pytest.raises(InputDataError, match="PREFOPT_CACHE_DIR"):  # before any cluster starts
        ExoskeletonUtility(seed=0).optimum(method="exact", lattice_levels=TINY, workers=1)
