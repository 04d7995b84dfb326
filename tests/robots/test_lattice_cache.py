"""Keys, paths and checked reads of cached gait lattices (tables evaluated in-process)."""

from __future__ import annotations

import subprocess
import sys
import warnings
from dataclasses import replace

import pytest

pytest.importorskip("pyarrow")

import numpy as np
import pandas as pd

from prefopt.exceptions import InputDataError, PrefoptError, PrefoptWarning
from prefopt.robots import ExoskeletonSpec, GaitEvaluator, build_exoskeleton
from prefopt.robots import lattice_cache as lc
from prefopt.robots.lattice import evaluate_block, lattice_indices

TINY = (2, 1, 1, 1, 1, 1)  # 2 gaits


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    """Every test caches under its own tmp folder, never in the user's cache."""
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(tmp_path / "cache"))
    return tmp_path / "cache"


@pytest.fixture(scope="module")
def physics() -> lc.LatticePhysics:
    return lc.LatticePhysics.from_evaluator()


@pytest.fixture(scope="module")
def table(physics) -> pd.DataFrame:
    return evaluate_block(lattice_indices(TINY), physics)


def test_errors_and_warnings_are_prefopt_ones():
    assert issubclass(lc.LatticeFileError, InputDataError)
    assert issubclass(lc.LatticeFileError, PrefoptError)
    assert issubclass(lc.LatticeCacheWarning, PrefoptWarning)


def test_key_is_the_same_in_another_process(physics):
    code = (
        "from prefopt.robots.lattice_cache import LatticePhysics, lattice_key; "
        "print(lattice_key(LatticePhysics.from_evaluator()), "
        "lattice_key(LatticePhysics.from_evaluator(), (2, 1, 1, 1, 1, 1)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], check=True, capture_output=True, text=True
    ).stdout.split()
    assert out == [lc.lattice_key(physics), lc.lattice_key(physics, TINY)]
    assert len(out[0]) == 64 and out[0] != out[1]


def test_key_changes_with_the_physics_and_the_grid(physics, monkeypatch):
    exo = build_exoskeleton()
    keys = {
        "default": lc.lattice_key(physics),
        "levels": lc.lattice_key(physics, TINY),
        "evaluator": lc.lattice_key(
            lc.LatticePhysics.from_evaluator(GaitEvaluator(exo, push_off=0.3))
        ),
        "generator": lc.lattice_key(
            lc.LatticePhysics.from_evaluator(GaitEvaluator(exo, num_knots=20))
        ),
        "efficiency": lc.lattice_key(
            lc.LatticePhysics.from_evaluator(GaitEvaluator(exo, positive_efficiency=0.5))
        ),
        "wearer": lc.lattice_key(
            lc.LatticePhysics.from_evaluator(
                GaitEvaluator(build_exoskeleton(ExoskeletonSpec(body_mass=80.0)))
            )
        ),
    }
    assert len(set(keys.values())) == len(keys)
    # the same settings given explicitly are the same physics
    same = GaitEvaluator(exo, push_off=0.5, double_support=0.2, num_knots=30)
    assert lc.lattice_key(lc.LatticePhysics.from_evaluator(same)) == keys["default"]
    monkeypatch.setattr(lc, "PHYSICS_REVISION", lc.PHYSICS_REVISION + 1)
    assert lc.lattice_key(physics) not in keys.values()
    monkeypatch.setattr(lc, "GAIT_STEPS", lc.GAIT_STEPS * 2)
    assert lc.lattice_key(physics) not in keys.values()


def test_configuration_is_unchanged_by_evaluating(evaluator):
    from prefopt.robots import GaitParameters

    fresh = GaitEvaluator(build_exoskeleton())
    before = lc.LatticePhysics.from_evaluator(fresh).config
    fresh.evaluate(GaitParameters.nominal())
    assert lc.LatticePhysics.from_evaluator(fresh).config == before
    assert lc.LatticePhysics.from_evaluator(evaluator).config == before


def test_rebuilt_evaluator_has_the_same_physics_or_is_refused():
    ev = GaitEvaluator(build_exoskeleton(ExoskeletonSpec(height=1.6)), push_off=0.3, ik_tol=2e-4)
    physics = lc.LatticePhysics.from_evaluator(ev)
    rebuilt = physics.build()
    assert rebuilt is not ev
    assert lc.LatticePhysics.from_evaluator(rebuilt).config == physics.config
    ev.generator.tol = 1e-8  # changed after construction: not a constructor setting
    with pytest.raises(lc.LatticeFileError, match="cannot be rebuilt"):
        lc.LatticePhysics.from_evaluator(ev).build()


def test_cache_dir_from_the_environment_else_the_user_cache(monkeypatch, tmp_path, cache):
    assert lc.cache_dir() == cache
    assert lc.default_lattice_path().parent == cache
    assert lc.default_lattice_path(levels=TINY).name.startswith("gait-lattice-2x1x1x1x1x1-")
    monkeypatch.delenv("PREFOPT_CACHE_DIR")
    platformdirs = pytest.importorskip("platformdirs")
    assert str(lc.cache_dir()) == platformdirs.user_cache_dir("prefopt", appauthor=False)
    monkeypatch.setitem(sys.modules, "platformdirs", None)  # not installed
    monkeypatch.setenv("HOME", str(tmp_path))
    assert lc.cache_dir() == tmp_path / ".cache" / "prefopt"


def test_write_then_read_round_trip_is_byte_reproducible(physics, table, tmp_path):
    a = lc.write_lattice(table, tmp_path / "a.parquet", physics, TINY)
    b = lc.write_lattice(table.copy(), tmp_path / "b.parquet", physics, TINY)
    assert a.read_bytes() == b.read_bytes()
    assert not list(tmp_path.glob(".*.tmp"))  # the temporary files were renamed
    pd.testing.assert_frame_equal(lc.read_lattice(a, physics), table, check_exact=True)


def test_read_refuses_other_physics_and_names_what_differs(physics, table, tmp_path):
    path = lc.write_lattice(table, tmp_path / "a.parquet", physics, TINY)
    other = lc.LatticePhysics.from_evaluator(GaitEvaluator(build_exoskeleton(), push_off=0.3))
    with pytest.raises(lc.LatticeFileError, match=r"other physics.*'physics'.*write it again"):
        lc.read_lattice(path, other)


def test_read_refuses_another_revision(physics, table, tmp_path, monkeypatch):
    path = lc.write_lattice(table, tmp_path / "a.parquet", physics, TINY)
    monkeypatch.setattr(lc, "PHYSICS_REVISION", lc.PHYSICS_REVISION + 1)
    with pytest.raises(lc.LatticeFileError, match=r"other physics.*'revision'"):
        lc.read_lattice(path, physics)


def test_read_refuses_missing_rows_columns_or_key(physics, table, tmp_path):
    path = lc.write_lattice(table.iloc[:1], tmp_path / "rows.parquet", physics, TINY)
    with pytest.raises(lc.LatticeFileError, match="1 rows; expected the 2 gaits"):
        lc.read_lattice(path, physics)
    swapped = table.iloc[::-1].reset_index(drop=True)
    path = lc.write_lattice(swapped, tmp_path / "order.parquet", physics, TINY)
    with pytest.raises(lc.LatticeFileError, match="in order"):
        lc.read_lattice(path, physics)
    path = lc.write_lattice(
        table.drop(columns="margin_torque"), tmp_path / "cols.parquet", physics, TINY
    )
    with pytest.raises(lc.LatticeFileError, match=r"missing \['margin_torque'\]"):
        lc.read_lattice(path, physics)
    table.to_parquet(tmp_path / "plain.parquet")  # pandas: no key
    with pytest.raises(lc.LatticeFileError, match="stores no lattice key"):
        lc.read_lattice(tmp_path / "plain.parquet", physics)
    with pytest.raises(InputDataError, match="no lattice file"):
        lc.read_lattice(tmp_path / "missing.parquet", physics)


def test_cached_lattice_ignores_a_stale_or_corrupt_file_with_a_warning(physics, table):
    path, found = lc.cached_lattice(physics, TINY)
    assert found is None and not path.exists()
    lc.write_lattice(table.iloc[:1], path, physics, TINY)  # a partial file at the right place
    with pytest.warns(lc.LatticeCacheWarning, match="ignoring the cached gait lattice"):
        assert lc.cached_lattice(physics, TINY)[1] is None
    path.write_bytes(b"not parquet")
    with pytest.warns(lc.LatticeCacheWarning, match="ignoring"):
        assert lc.cached_lattice(physics, TINY)[1] is None
    lc.write_lattice(table, path, physics, TINY)
    with warnings.catch_warnings():
        warnings.simplefilter("error", lc.LatticeCacheWarning)
        again, found = lc.cached_lattice(physics, TINY)
    assert again == path and found is not None
    assert np.array_equal(found["gait"].to_numpy(), table["gait"].to_numpy())


def test_spec_fields_all_enter_the_key(physics):
    spec = build_exoskeleton().spec
    changed = replace(spec, friction=0.6)
    ev = GaitEvaluator(build_exoskeleton(changed))
    assert lc.lattice_key(lc.LatticePhysics.from_evaluator(ev)) != lc.lattice_key(physics)


def test_settings_are_keyed_by_value_never_by_identity():
    import enum

    class Model(enum.Enum):
        RIGID = "rigid"

    spec = ExoskeletonSpec()
    keyed = lc._canonical({"b": Model.RIGID, "a": spec, "c": (1.0, float("inf"))})
    assert list(keyed) == ["a", "b", "c"]
    assert keyed["b"] == "rigid" and keyed["c"] == [1.0, "inf"]
    assert keyed["a"]["type"].endswith("ExoskeletonSpec") and keyed["a"]["body_mass"] == 70.0
    with pytest.raises(InputDataError, match="cannot key a setting of type object"):
        lc._canonical({"x": object()})


def test_a_corrupt_lattice_file_read_explicitly_is_a_lattice_file_error(physics, tmp_path):
    path = tmp_path / "corrupt.parquet"
    path.write_bytes(b"PAR1 truncated PAR1")
    with pytest.raises(lc.LatticeFileError, match="cannot be read as a Parquet lattice"):
        lc.read_lattice(path, physics)


def test_an_unusable_cache_folder_is_refused_before_writing(physics, table, tmp_path, monkeypatch):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    monkeypatch.setenv("PREFOPT_CACHE_DIR", str(blocker))
    path = lc.default_lattice_path(physics, TINY)
    assert "is not a folder" in lc.folder_problem(path.parent)
    assert lc.cached_lattice(physics, TINY) == (path, None)  # nothing there, no error
    with pytest.raises(InputDataError, match="is not a folder; set PREFOPT_CACHE_DIR"):
        lc.write_lattice(table, path, physics, TINY)
    with pytest.raises(InputDataError, match="cannot write lattice files"):
        lc.ensure_folder(blocker / "deeper")
    assert lc.folder_problem(tmp_path / "new" / "folder") is None  # creatable
    assert not (tmp_path / "new").exists()  # and not created by the check


def test_a_relative_cache_dir_is_made_absolute(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("PREFOPT_CACHE_DIR", "rel/cache")
    assert lc.cache_dir() == tmp_path / "rel" / "cache"
