"""ExperimentSpec: expansion, bounds, and errors that name the field."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from pydantic import ValidationError

from casrl import RunSpec
from casrl.config import EvalConfig

from service.experiments.spec import MAX_JOBS, ExperimentSpec, SpecError, load_spec_file
from service.core.jobs import job_id_for

ROOT = Path(__file__).resolve().parents[2]


def spec(**kw: object) -> ExperimentSpec:
    data: dict[str, object] = {"name": "t", "env": "cartpole", "methods": ["casrl"], "seeds": 2}
    data.update(kw)
    return ExperimentSpec.model_validate(data)


def fields(exc: ValidationError) -> set[str]:
    return {".".join(str(p) for p in e["loc"]) for e in exc.errors()}


def test_expands_env_method_seed_in_a_stable_order() -> None:
    s = spec(seeds=[3, 1], methods=[{"name": "casrl", "overrides": {"cem.population": 20}}], overrides={"cem.iterations": 1})
    plans = s.expand()
    assert [(p.env, p.method, p.seed) for p in plans] == [("cartpole", "casrl", 3), ("cartpole", "casrl", 1)]
    assert all(isinstance(p, RunSpec) for p in plans)  # the library's contract, not a copy of it
    assert plans[0].overrides == {"cem.iterations": 1, "cem.population": 20}
    assert s.job_count == 2 and s.expand() == plans


def test_seed_count_means_zero_to_n_minus_one() -> None:
    assert spec(seeds=3).seed_list == [0, 1, 2]


def test_job_ids_are_deterministic_and_path_safe() -> None:
    a = job_id_for("exp_0123456789abcdef", "cartpole", "casrl", 0)
    assert a == job_id_for("exp_0123456789abcdef", "cartpole", "casrl", 0)
    assert a != job_id_for("exp_0123456789abcdef", "cartpole", "casrl", 1)
    assert a.startswith("job_") and a[4:].isalnum() and len(a) == 28


def test_grid_becomes_eval_overrides() -> None:
    s = spec(grid={"size": {"l": 3, "p_m": 2}, "episodes_per_cell": 2})
    ov = s.run_overrides(s.methods[0])
    assert ov["eval.grid_size"] == {"l": 3, "p_m": 2} and ov["eval.episodes_per_cell"] == 2


@pytest.mark.parametrize(
    ("change", "field"),
    [
        ({"env": "mountaincar"}, "env"),
        ({"methods": ["nope"]}, "methods.0.name"),
        ({"methods": []}, "methods"),
        ({"methods": ["casrl", "casrl"]}, "methods"),
        ({"seeds": 0}, "seeds"),
        ({"seeds": [1, 1]}, "seeds"),
        ({"seeds": [-1]}, "seeds"),
        ({"episodes": 0}, "episodes"),
        ({"preset": "huge"}, "preset"),
        ({"priority": "urgent"}, "priority"),
        ({"resources": {"device": "tpu"}}, "resources.device"),
        ({"resources": {"threads": 0}}, "resources.threads"),
        ({"overrides": {"bad key": 1}}, "overrides"),
        ({"colour": "red"}, "colour"),
        ({"grid": {"size": 0}}, "grid.size"),
    ],
)
def test_bad_specs_name_their_field(change: dict, field: str) -> None:
    with pytest.raises(ValidationError) as info:
        spec(**change)
    assert any(f == field or f.startswith(field + ".") for f in fields(info.value)), fields(info.value)


def test_the_grid_is_the_librarys_eval_config() -> None:
    """``size``/``axes`` (the spec's names) and ``grid_size``/``grid_axes`` (the library's) both validate."""
    a = spec(grid={"size": {"l": 3}, "axes": ["l"], "episodes_per_cell": 2})
    b = spec(grid={"grid_size": {"l": 3}, "grid_axes": ["l"], "episodes_per_cell": 2})
    assert isinstance(a.grid, EvalConfig) and a.grid == b.grid and a.spec_hash() == b.spec_hash()
    assert a.model_dump()["grid"]["size"] == {"l": 3}  # stored under the spec's names
    run = a.expand()[0]
    assert run.overrides == {"eval.mode": "grid", "eval.grid_size": {"l": 3}, "eval.episodes_per_cell": 2, "eval.grid_axes": ["l"]}
    assert "eval.sample_episodes" not in run.overrides  # left out: the preset's


def test_job_limit() -> None:
    assert spec(seeds=MAX_JOBS).job_count == MAX_JOBS
    with pytest.raises(ValidationError, match=r"seeds: .* exceed the limit of 10000"):
        spec(seeds=[*range(MAX_JOBS)], env=["cartpole", "feeding"])


def test_grid_limit_uses_the_environments_space() -> None:
    spec(grid={"size": 7})  # 7^3 = 343 cells for cart-pole's three parameters
    with pytest.raises(ValidationError, match="grid: 512 cells"):
        spec(grid={"size": 8})


def test_override_keys_are_checked_against_the_library_config() -> None:
    spec(overrides={"cem.population": 10}).check_configs()
    with pytest.raises(SpecError) as info:
        spec(overrides={"cem.populashun": 10}).check_configs()
    assert info.value.field == "overrides" and "populashun" in info.value.message
    with pytest.raises(SpecError) as info:
        spec(methods=[{"name": "casrl", "overrides": {"planner.horizon": -3}}]).check_configs()
    assert info.value.field == "methods.0.overrides"


def test_example_yaml_parses() -> None:
    path = ROOT / "examples" / "cartpole-smoke.yaml"
    data = yaml.safe_load(path.read_text())
    assert {m["name"] for m in data["methods"]} == {"casrl", "pets"} and data["seeds"] == 2
    from casrl import available_methods

    if "pets" not in available_methods():
        pytest.skip("the library has no 'pets' method yet")
    s = load_spec_file(path)
    assert s.job_count == 4
    s.check_configs()


@pytest.mark.parametrize("path", sorted((ROOT / "examples").rglob("*.yaml")), ids=lambda p: str(p.relative_to(ROOT)))
def test_every_example_spec_validates_and_resolves(path: Path) -> None:
    """A newcomer submits these as they are: each must pass validation and resolve every job's config."""
    spec = ExperimentSpec.model_validate(yaml.safe_load(path.read_text()))
    spec.check_configs()
    assert spec.expand()
