"""The checks ``POST /experiments`` applies, applied to every configuration an export carries, so an
import cannot plant a spec, a RunSpec or a resolved configuration that a submission would be refused."""

from __future__ import annotations

import json
from typing import Any

from service.core.contract import resolved_config, run_key
from service.results.transfer.layout import ExportError
from service.results.transfer.reading import Export

def _field(loc: Any, renames: dict[str, str] | None = None) -> str:
    """A pydantic error location (or a SpecError field) as a dotted name, with leading parts renamed."""
    text = ".".join(str(p) for p in loc) if isinstance(loc, (tuple, list)) else str(loc)
    for old, new in (renames or {}).items():
        if text == old or text.startswith(old + "."):
            return new + text[len(old):]
    return text


def _refusal(prefix: str, exc: Exception, renames: dict[str, str] | None = None) -> ExportError:
    """An ExportError naming the field, as POST /experiments names it (pydantic's loc or SpecError's field)."""
    from pydantic import ValidationError

    from service.experiments.spec import SpecError

    if isinstance(exc, SpecError):
        return ExportError(f"{prefix}{_field(exc.field, renames)}: {exc.message}")
    if isinstance(exc, ValidationError):
        err = exc.errors()[0]
        return ExportError(f"{prefix}{_field(err.get('loc', ()), renames)}: {err.get('msg')}")
    return ExportError(f"{prefix}{exc}")


#: a one-job spec's fields, named as the RunSpec names them
_JOB_FIELDS = {"methods.0.overrides": "run_spec.overrides", "methods.0.name": "run_spec.method",
               "methods.0": "run_spec.method", "methods": "run_spec.method", "resources.device": "run_spec.device",
               "resources.threads": "run_spec.threads", "resources": "run_spec", "seeds": "run_spec.seed",
               "episodes": "run_spec.episodes", "preset": "run_spec.preset", "overrides": "run_spec.overrides",
               "grid": "run_spec.overrides", "env": "run_spec.env"}


def _job_as_spec(run: Any) -> Any:
    """The job's RunSpec as the one-job spec POST /experiments would expand it from."""
    from service.experiments.spec import ExperimentSpec

    return ExperimentSpec.model_validate({
        "name": "imported job", "env": run.env, "methods": [{"name": run.method, "overrides": run.overrides}],
        "seeds": [run.seed], "episodes": run.episodes, "preset": run.preset,
        "resources": {"device": run.device, "threads": run.threads},
    })


def check_configs(exp_data: Export) -> None:
    """Every configuration in the export passes what ``POST /experiments`` checks, or ExportError names the field.

    The experiment's spec goes through ``ExperimentSpec`` and ``check_configs``.  Each job's
    RunSpec must be one that spec code expands (a one-job spec of its env, method, seed and
    overrides) and passes the same checks, the size bounds included.  The configuration a
    job row keeps must be what its RunSpec resolves to here; one stored by another library
    version (its run key differs from today's) passes the same size bounds instead.
    """
    from pydantic import ValidationError

    from casrl.spec import RunSpec
    from service.experiments.spec import ExperimentSpec, SpecError

    try:
        spec = ExperimentSpec.model_validate(exp_data.experiment.get("spec"))
        spec.check_configs()
    except (ValidationError, SpecError) as exc:
        raise _refusal("the experiment's spec: ", exc) from exc
    checked: set[str] = set()  # jobs that differ only by seed share one check
    for j in exp_data.jobs:
        prefix = f"jobs.json: job {j['id']}: "
        try:
            run = RunSpec.model_validate(j.get("run_spec"))
        except ValidationError as exc:
            raise _refusal(prefix + "run_spec.", exc) from exc
        if (run.env, run.method, run.seed) != (j["env"], j["method"], int(j["seed"])):
            raise ExportError(f"{prefix}run_spec: its env, method and seed are not the job's")
        key = run.model_copy(update={"seed": 0}).model_dump_json()
        if key not in checked:
            try:
                one = _job_as_spec(run)
                if one.expand()[0].model_dump() != run.model_copy(update={"seed": one.seed_list[0]}).model_dump():
                    raise ExportError(f"{prefix}run_spec: not a job that POST /experiments creates")
                one.check_configs()
            except (ValidationError, SpecError) as exc:
                raise _refusal(prefix, exc, _JOB_FIELDS) from exc
            checked.add(key)
        config = j.get("config")
        if config is None or not j.get("config_matches_run_key", True):
            continue  # not stored (see _job_row): the worker resolves the RunSpec
        if config != resolved_config(run):
            _check_foreign_config(prefix, j, run, config)


def _difference(a: Any, b: Any, path: str = "") -> str | None:
    """The first dotted key where ``a`` and ``b`` differ, with both values (None when equal)."""
    if isinstance(a, dict) and isinstance(b, dict):
        for key in sorted(set(a) | set(b), key=str):
            found = _difference(a.get(key), b.get(key), f"{path}.{key}" if path else str(key))
            if found is not None:
                return found
        return None
    return None if a == b else f"{path} ({json.dumps(a)[:80]}, here {json.dumps(b)[:80]})"


def _check_foreign_config(prefix: str, j: dict[str, Any], run: Any, config: Any) -> None:
    """A stored configuration other than today's resolution: only from another library version, within bounds."""
    from pydantic import ValidationError

    from casrl.config import Config
    from casrl.registry import method_class
    from service.experiments.spec import SpecError

    if j.get("run_key") == run_key(run):
        where = _difference(config, resolved_config(run)) or "config"
        raise ExportError(f"{prefix}config.{where}: not what its run_spec resolves to, though its run key is this library's")
    try:
        cfg = Config.model_validate(config)
        method_class(run.method).validate_config(cfg)
        one = _job_as_spec(run)
        one._check_size(run.env, 0, one.methods[0], cfg)
    except SpecError as exc:
        raise ExportError(f"{prefix}config: {exc.message}") from exc
    except (ValidationError, ValueError) as exc:
        raise _refusal(prefix + "config.", exc) from exc
