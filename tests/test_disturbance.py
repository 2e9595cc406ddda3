"""Disturbance spaces: the paper's T_pre / T_adapt table and the evaluation grid."""

from __future__ import annotations

import json

import numpy as np
import pytest

from casrl.envs.disturbance import CARTPOLE_SPACE, DisturbanceSpace, GridCell, ParamRange


def test_cartpole_space_matches_paper_table():
    assert CARTPOLE_SPACE.names == ("l", "p_m", "c_m")
    assert CARTPOLE_SPACE.nominal() == {"l": 0.6, "p_m": 0.6, "c_m": 0.6}
    for p in CARTPOLE_SPACE.params:
        assert (p.low, p.high) == (0.2, 1.0)
    assert CARTPOLE_SPACE["l"].unit == "m"
    assert CARTPOLE_SPACE["p_m"].unit == CARTPOLE_SPACE["c_m"].unit == "kg"


def test_samples_lie_in_range_reproduce_and_are_uniform():
    a = [CARTPOLE_SPACE.sample(np.random.default_rng(7)) for _ in range(3)]
    b = [CARTPOLE_SPACE.sample(np.random.default_rng(7)) for _ in range(3)]
    assert a == b
    assert CARTPOLE_SPACE.sample(np.random.default_rng(8)) != a[0]

    rng = np.random.default_rng(0)
    draws = np.array([[d[n] for n in CARTPOLE_SPACE.names] for d in (CARTPOLE_SPACE.sample(rng) for _ in range(4000))])
    assert draws.min() >= 0.2 and draws.max() <= 1.0
    # U[0.2, 1.0]: mean 0.6, std 0.8/sqrt(12) = 0.231; standard error of the mean ~0.004
    np.testing.assert_allclose(draws.mean(axis=0), 0.6, atol=0.02)
    np.testing.assert_allclose(draws.std(axis=0), 0.8 / np.sqrt(12), atol=0.01)
    assert (draws.min(axis=0) < 0.21).all() and (draws.max(axis=0) > 0.99).all()
    # independent axes
    corr = np.corrcoef(draws.T)
    assert np.abs(corr[np.triu_indices(3, 1)]).max() < 0.06


def test_grid_5_covers_the_box_with_unique_index_ids():
    cells = CARTPOLE_SPACE.grid(5)
    assert len(cells) == 125
    assert all(isinstance(c, GridCell) for c in cells)
    assert len({c.cell for c in cells}) == 125
    expected = np.linspace(0.2, 1.0, 5)
    for k, name in enumerate(CARTPOLE_SPACE.names):
        values = sorted({c.params[name] for c in cells})
        np.testing.assert_allclose(values, expected)
        assert 0.2 in values and 1.0 in values
        for c in cells:
            assert c.params[name] == pytest.approx(expected[c.index[k]])
    for c in cells:
        assert c.cell == "-".join(map(str, c.index))
    # last parameter varies fastest
    assert cells[0].cell == "0-0-0" and cells[1].cell == "0-0-1" and cells[-1].cell == "4-4-4"
    assert cells[0].params == {"l": 0.2, "p_m": 0.2, "c_m": 0.2}
    assert cells[-1].params == {"l": 1.0, "p_m": 1.0, "c_m": 1.0}


def test_grid_per_axis_sizes_and_fixed_axes_at_nominal():
    cells = CARTPOLE_SPACE.grid({"l": 3, "p_m": 4})
    assert len(cells) == 12
    assert {c.params["c_m"] for c in cells} == {0.6}
    assert {c.index[2] for c in cells} == {0}
    np.testing.assert_allclose(sorted({c.params["l"] for c in cells}), np.linspace(0.2, 1.0, 3))
    np.testing.assert_allclose(sorted({c.params["p_m"] for c in cells}), np.linspace(0.2, 1.0, 4))

    cells = CARTPOLE_SPACE.grid(2, axes=["p_m"])
    assert [c.params for c in cells] == [
        {"l": 0.6, "p_m": 0.2, "c_m": 0.6},
        {"l": 0.6, "p_m": 1.0, "c_m": 0.6},
    ]
    assert [c.cell for c in cells] == ["0-0-0", "0-1-0"]

    # a one-point axis is the nominal point, not the low end
    assert [c.params for c in CARTPOLE_SPACE.grid(1)] == [CARTPOLE_SPACE.nominal()]
    assert len(CARTPOLE_SPACE.grid({"l": 5, "p_m": 1, "c_m": 5})) == 25
    assert len(CARTPOLE_SPACE.grid({"l": 3}, axes=["l"])) == 3


@pytest.mark.parametrize(
    "kwargs",
    [
        {"size": 0},
        {"size": -2},
        {"size": 2.5},
        {"size": True},
        {"size": "5"},
        {"size": {"l": 0}},
        {"size": {"length": 3}},
        {"size": {}},
        {"size": 3, "axes": ["l", "mass"]},
        {"size": 3, "axes": []},
        {"size": 3, "axes": ["l", "l"]},
        {"size": 3, "axes": "l"},
        {"size": {"l": 3}, "axes": ["p_m"]},
    ],
)
def test_grid_rejects_bad_sizes_and_names(kwargs):
    with pytest.raises(ValueError):
        CARTPOLE_SPACE.grid(**kwargs)


def test_validate_fills_nominal_and_accepts_the_whole_adapt_range():
    assert CARTPOLE_SPACE.validate(None) == CARTPOLE_SPACE.nominal()
    assert CARTPOLE_SPACE.validate({}) == CARTPOLE_SPACE.nominal()
    assert CARTPOLE_SPACE.validate({"l": 0.2}) == {"l": 0.2, "p_m": 0.6, "c_m": 0.6}
    out = CARTPOLE_SPACE.validate({"l": 1.0, "p_m": np.float32(0.25), "c_m": 1})
    assert out == {"l": 1.0, "p_m": pytest.approx(0.25), "c_m": 1.0}
    assert all(type(v) is float for v in out.values())


@pytest.mark.parametrize(
    "params",
    [
        {"l": 0.19},
        {"c_m": 1.0001},
        {"p_m": -0.5},
        {"l": float("nan")},
        {"l": float("inf")},
        {"l": "long"},
        {"mass": 0.5},
    ],
)
def test_validate_rejects_unknown_and_out_of_range(params):
    with pytest.raises(ValueError):
        CARTPOLE_SPACE.validate(params)


def test_to_dict_is_json_and_round_trips():
    d = CARTPOLE_SPACE.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert [p["name"] for p in d["params"]] == ["l", "p_m", "c_m"]
    again = DisturbanceSpace.from_dict(d)
    assert again.params == CARTPOLE_SPACE.params


def test_bad_spaces_are_rejected():
    with pytest.raises(ValueError):
        ParamRange("a", 1.0, 0.5, 0.7)
    with pytest.raises(ValueError):
        ParamRange("a", 0.0, 1.0, 1.5)
    with pytest.raises(ValueError):
        DisturbanceSpace([ParamRange("a", 0, 1, 0.5), ParamRange("a", 0, 2, 1)])
    with pytest.raises(ValueError):
        DisturbanceSpace([])
