"""Study configs: the shipped ones, TOML parsing and validation."""

from __future__ import annotations

from pathlib import Path

import pytest

from prefopt.exceptions import InputDataError
from prefopt.robots.gait_parameters import GAIT_BOUNDS, GAIT_PARAMETER_NAMES, GAIT_STEPS
from prefopt.session.config import SessionConfig, load_config, shipped_configs


def test_shipped_configs_are_exo_gait_and_cospar_2d():
    assert set(shipped_configs()) >= {"exo-gait", "cospar-2d"}
    exo = load_config("exo-gait")
    assert exo.strategy == "linecospar" and "coactive" in exo.answers
    assert exo.parameter_names == GAIT_PARAMETER_NAMES
    assert [p.lower for p in exo.parameters] == GAIT_BOUNDS[0].tolist()
    assert [p.upper for p in exo.parameters] == GAIT_BOUNDS[1].tolist()
    assert [p.step for p in exo.parameters] == GAIT_STEPS.tolist()
    grid = load_config("cospar-2d")
    assert grid.strategy == "cospar"
    assert [p.grid_size for p in grid.parameters] == [30, 30]


def test_dict_round_trip_gives_the_same_config():
    for name in shipped_configs():
        cfg = load_config(name)
        assert SessionConfig.from_dict(cfg.to_dict()) == cfg


def test_toml_file_is_read_and_overrides_the_preset(tmp_path: Path):
    path = tmp_path / "mine.toml"
    path.write_text(
        'name = "mine"\nseed = 3\n[strategy]\nkind = "cospar"\nn = 2\nb = 0\n'
        '[model]\npreset = "cospar-2d"\nlengthscale = 0.3\n[noise]\npreference = 0.02\n'
        '[[parameters]]\nname = "speed"\nunit = "m/s"\nlower = 0.5\nupper = 1.5\nstep = 0.1\n'
    )
    cfg = load_config(path)
    assert (cfg.name, cfg.seed, cfg.num_samples, cfg.buffer_size) == ("mine", 3, 2, 0)
    gp = cfg.gp_values()
    assert gp["lengthscale"] == 0.3 and gp["noise"] == 0.02 and gp["outputscale"] == 1e-4
    assert cfg.parameters[0].grid_size == 11


@pytest.mark.parametrize(
    "text, match",
    [
        ('name = "x"\n', "parameters"),
        ('bogus = 1\n[[parameters]]\nname = "a"\nlower = 0\nupper = 1\nstep = 0.1\n', "unknown"),
        ('[strategy]\nn = 3\nb = 0\n[[parameters]]\nname="a"\nlower=0\nupper=1\nstep=0.1\n', "one"),
        ('[[parameters]]\nname = "a"\nlower = 1\nupper = 0\nstep = 0.1\n', "lower < upper"),
        (
            '[model]\npreset = "nope"\n[[parameters]]\nname="a"\nlower=0\nupper=1\nstep=0.1\n',
            "preset",
        ),
        ("not toml [", "invalid TOML"),
    ],
)
def test_bad_toml_raises_input_data_error(text: str, match: str):
    with pytest.raises(InputDataError, match=match):
        SessionConfig.from_toml(text)


def test_unknown_config_name_lists_the_shipped_ones():
    with pytest.raises(InputDataError, match="exo-gait"):
        load_config("no-such-config")


_PARAM = '[[parameters]]\nname = "a"\nlower = 0.0\nupper = 1.0\nstep = 0.25\n'


@pytest.mark.parametrize(
    "head, match",
    [
        ("strategy = 3\n", r"\[strategy\] must be a table"),
        ("coactive = 3\n", r"\[coactive\] must be a table"),
        ("name = 5\n", "name must be a string"),
        ("description = 5\n", "description must be a string"),
        ('[strategy]\nsnap = "no"\n', "strategy.snap must be true or false"),
        ("[strategy]\nn = 1.0\n", "strategy.n must be an int"),
        ("[strategy]\nmax_redraws = 9223372036854775807\n", "strategy.max_redraws"),
        ('[model]\noutputscale = "big"\n', "model.outputscale must be a real number"),
        ("[model]\nlengthscale = true\n", "model.lengthscale must be a real number"),
        ("[coactive]\nlittle = true\nlot = 3\n", "integer steps"),
    ],
)
def test_ill_typed_config_values_are_refused(head: str, match: str):
    with pytest.raises(InputDataError, match=match):
        SessionConfig.from_toml(head + _PARAM)


def test_a_non_string_unit_and_a_range_beyond_float64_are_refused():
    with pytest.raises(InputDataError, match="unit must be a string"):
        SessionConfig.from_toml(_PARAM + "unit = 3\n")
    text = '[[parameters]]\nname = "a"\nlower = -1e308\nupper = 1e308\nstep = 1e308\n'
    with pytest.raises(InputDataError, match="upper - lower must be a finite"):
        SessionConfig.from_toml(text)
