"""A campaign folder's identity: its ``campaign.json`` read back, the check that a folder
may hold a given campaign, the folders of older versions, and the state a resume starts
from.

Apart from the orchestration because the report and the summaries read folders too,
without running anything, and because a folder outlives the version that wrote it: what
older versions stored (format 1, settings renamed since, entries added since) is read
here and nowhere else.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._settings import settings_not_changing_runs
from ._experiment import Experiment, setting_defaults
from ._storage import (
    LOCK_FILE,
    RUNS_DIR,
    DamagedRun,
    file_sha256,
    read_run,
    run_path,
    verified_record,
)
from ._task import finite_or_none, timing_sums, violating_steps

_log = logging.getLogger("snmpc")

CAMPAIGN_FILE = "campaign.json"
SOURCE_COPY = "experiment_source.py"
#: Version of the campaign folder layout (snmpc 0.1 wrote folders without it: format 1).
FORMAT = 2
#: The largest campaign (runs of all controllers) one call runs, and the most runs per
#: controller a folder may describe.
MAX_RUNS = 10_000_000
#: A memory address in a repr, as :class:`Experiment` leaves it out of its settings.
ADDRESS = re.compile(r" at 0x[0-9a-fA-F]+")


@dataclass
class Campaign:
    """What a campaign folder says about itself (its ``campaign.json``, read back).

    Parameters
    ----------
    out : pathlib.Path
        The folder.
    format : int
        Layout version: 2 for this snmpc, 1 for folders of snmpc 0.1.
    experiment : dict
        The experiment's settings (:meth:`Experiment.to_dict`; for format 1, the old
        settings).
    presentation : dict
        Names, labels, units and metrics for the report (the experiment's
        :class:`~snmpc.experiment.Presentation`).
    source : dict or None
        How to load the experiment again (spec and parameters), when known.
    controllers : list of str
        The controllers, in order.
    n_runs : int
        Runs per controller.
    seed : int
        Study seed.
    label : str
        Prefix of the run files (``run``; another for format 1).
    """

    out: Path
    format: int
    experiment: dict[str, Any]
    presentation: dict[str, Any]
    source: dict[str, Any] | None
    controllers: list[str]
    n_runs: int
    seed: int
    label: str = "run"


def _read_json(path: Path, what: str) -> dict[str, Any]:
    try:
        with open(path, encoding="utf-8") as fh:
            data = json.load(fh)
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"cannot read the {what} {path}: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError(f"{path} is not a {what}")
    return data


def load_campaign(out_dir: str | os.PathLike[str]) -> Campaign:
    """Read a campaign folder's ``campaign.json`` (of this version or of snmpc 0.1).

    Parameters
    ----------
    out_dir : path-like
        The campaign folder.

    Returns
    -------
    Campaign
        Its description.

    Raises
    ------
    FileNotFoundError
        If the folder or its ``campaign.json`` does not exist.
    ValueError
        If ``campaign.json`` cannot be read or is not a campaign file: a field missing,
        or one no campaign writes (``n_runs`` not from 1 to ``MAX_RUNS``,
        ``controllers`` not a list of distinct names, ...), named in the message.
    """
    out = Path(out_dir)
    if not out.is_dir():
        raise FileNotFoundError(f"no campaign folder {out}")
    path = out / CAMPAIGN_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{out} holds no {CAMPAIGN_FILE}: it is not a campaign folder")
    m = _read_json(path, "campaign file")
    if isinstance(m.get("format"), int) and m["format"] > FORMAT:
        raise ValueError(
            f"{path} is a campaign of a newer snmpc (format {m['format']}; this one reads "
            f"up to {FORMAT}): upgrade snmpc to read it"
        )
    try:
        if m.get("format") == FORMAT:
            return Campaign(
                out=out,
                format=FORMAT,
                experiment=_mapping(path, "experiment", m["experiment"]),
                presentation=_presentation(path, m["presentation"]),
                source=_mapping(path, "source", m.get("source"), optional=True),
                controllers=_controllers(path, m["controllers"]),
                n_runs=_count(path, "n_runs", m["n_runs"]),
                seed=_seed(path, "seed", m["seed"]),
            )
        if isinstance(m.get("settings"), dict):  # snmpc 0.1: settings, n_<label>s
            counts = [k for k in m if k.startswith("n_") and isinstance(m[k], int)]
            label = counts[0][2:-1] if counts else "run"
            settings = dict(m["settings"])
            return Campaign(
                out=out,
                format=1,
                experiment=settings,
                presentation={},
                source=_legacy_source(settings),
                controllers=_controllers(path, m["controllers"]),
                n_runs=_count(path, counts[0], m[counts[0]]) if counts else 0,
                seed=_seed(path, "settings.seed", settings.get("seed", 0)),
                label=label,
            )
    except KeyError as exc:
        raise ValueError(f"{path} is not a campaign file: it has no {exc}") from None
    raise ValueError(f"{path} is not a campaign file (no 'experiment' and no 'settings')")


# A campaign.json is read by the report and the summaries, which trust it for what to
# look for: a value edited by hand must fail here, in one line naming the field, not as
# a loop of ten million runs or a string read as a list of one-letter controllers.


def _bad(path: Path, field: str, must: str, value: Any) -> ValueError:
    shown = repr(value)
    shown = shown if len(shown) <= 60 else shown[:57] + "..."
    return ValueError(f"{path} is not a campaign file: its {field!r} must be {must}, got {shown}")


def _count(path: Path, field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 1 <= value <= MAX_RUNS:
        raise _bad(path, field, f"a whole number from 1 to {MAX_RUNS}", value)
    return value


def _seed(path: Path, field: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < 0:
        raise _bad(path, field, "a whole number >= 0", value)
    return value


def _mapping(path: Path, field: str, value: Any, optional: bool = False) -> Any:
    if value is None and optional:
        return None
    if not isinstance(value, dict):
        raise _bad(path, field, "an object" + (" or null" if optional else ""), value)
    return dict(value)


def _controllers(path: Path, value: Any) -> list[str]:
    names = value if isinstance(value, list) else None
    if (
        not names
        or not all(isinstance(c, str) and c and not set(c) & set("/\\") for c in names)
        or len(set(names)) != len(names)
    ):
        raise _bad(path, "controllers", "a list of distinct controller names", value)
    return list(names)


def _presentation(path: Path, value: Any) -> dict[str, Any]:
    pres = _mapping(path, "presentation", value)
    metrics = pres.get("metrics", [])
    if not isinstance(metrics, list) or not all(
        isinstance(s, dict) and isinstance(s.get("name"), str) for s in metrics
    ):
        raise _bad(path, "presentation.metrics", "a list of metrics with a name", metrics)
    constraints = pres.get("constraints", [])
    if not isinstance(constraints, list) or not all(isinstance(c, str) for c in constraints):
        raise _bad(path, "presentation.constraints", "a list of names", constraints)
    return pres


#: Settings of snmpc 0.1 that the experiments of this version call otherwise.
_LEGACY_NAMES = {"days": "duration", "nominal_penalty": "deterministic_penalty"}


def _legacy_source(settings: dict[str, Any]) -> dict[str, Any] | None:
    """How to load the experiment of an snmpc 0.1 folder: its ``example``, registered."""
    spec = settings.get("example")
    if not isinstance(spec, str):
        return None
    params = {
        _LEGACY_NAMES.get(k, k): (tuple(v) if isinstance(v, list) else v)
        for k, v in settings.items()
        if k not in ("example", "seed")
    }
    return {"spec": spec, "parameters": params}


def _holds_files(out: Path) -> bool:
    """Whether ``out`` holds anything but temporaries and a lock."""
    return out.is_dir() and any(
        not p.name.endswith(".tmp") and p.name != LOCK_FILE for p in out.iterdir()
    )


#: The entries naming the experiment's own controllers (names, digests of their code).
_OWN_CONTROLLERS = ("controllers", "controllers_code")


def _differences(stored: dict[str, Any], given: dict[str, Any]) -> list[str]:
    """The entries of the stored experiment that the given one changes.

    A folder written by an older snmpc lacks the entries of newer settings: such an
    entry differs only when the given value is not that setting's default (which is
    what the older version ran), and an identity entry it lacks (a digest) is not
    compared. The certificate's settings are never compared: they change no run. A
    controller of the experiment's own added since is no change either (the stored runs
    do not depend on it): only the stored ones must be there, with the same code.
    """
    given = json.loads(json.dumps(given))
    defaults = _setting_defaults()
    out = []
    for k in set(stored) | set(given):
        if k in _NOT_COMPARED:
            continue
        if k in _OWN_CONTROLLERS and k in stored and isinstance(given.get(k), list | dict):
            kept = stored[k]
            if isinstance(kept, list) and set(kept) <= set(given[k]):
                continue
            if isinstance(kept, dict) and all(given[k].get(n) == v for n, v in kept.items()):
                continue
        if k not in stored:
            if k in defaults and given.get(k) == defaults[k]:
                continue
            if k not in defaults and k.endswith(("_draws", "_code")):
                continue
        if _without_addresses(stored.get(k)) != _without_addresses(given.get(k)):
            out.append(k)
    return sorted(out)


#: Settings that change no run: the certificate is drawn on its own stream, beside the
#: runs (a resumed campaign may certify its new runs differently; ``certificate_checks``
#: counts what was certified).
_NOT_COMPARED = settings_not_changing_runs()


def _without_addresses(value: Any) -> Any:
    """A stored repr without memory addresses (folders written before they were left out)."""
    return ADDRESS.sub("", value) if isinstance(value, str) else value


def _setting_defaults() -> dict[str, Any]:
    return json.loads(json.dumps(setting_defaults(), default=repr))


def check_out_dir(out: Path, experiment: Experiment, seed: int, resume: bool) -> None:
    """Raise ``ValueError`` when ``out`` cannot hold this campaign (nothing is written)."""
    if out.exists() and not out.is_dir():
        raise ValueError(f"out_dir {out} exists and is not a folder")
    if not _holds_files(out):
        return
    if not (out / CAMPAIGN_FILE).is_file():
        raise ValueError(
            f"out_dir {out} is not empty and holds no {CAMPAIGN_FILE}: "
            "it is not a campaign folder; choose an empty or new folder"
        )
    stored = load_campaign(out)
    if stored.format != FORMAT:
        raise ValueError(
            f"out_dir {out} holds a campaign of an older snmpc (format {stored.format}); "
            "report it, or run the new campaign into another folder"
        )
    diff = _differences(stored.experiment, experiment.to_dict())
    if stored.seed != seed:
        diff.append("seed")
    if diff:
        what = "cannot resume the campaign in" if resume else "out_dir"
        tail = "" if resume else "; choose another folder"
        raise ValueError(
            f"{what} {out}: its stored experiment differs from the given one in "
            f"{', '.join(diff)}{tail}"
        )


def prepare_runs(out: Path, names: Sequence[str], n_runs: int, resume: bool) -> int:
    """Clear the grid's stored files (but, with ``resume``, its finished runs); return how
    many runs are finished.

    One pass over each controller's folder, without holding its listing: the start of a
    campaign of a million runs neither keeps a million names nor reads a folder twice. A
    finished run whose record or file is damaged (its record's checksum, its file's
    SHA-256) is removed and run again.
    """
    done = 0
    damaged: list[str] = []
    for c in names:
        folder = out / RUNS_DIR / c
        if not folder.is_dir():
            continue
        with os.scandir(folder) as entries:
            for entry in entries:
                m = _FILE.match(entry.name)
                if m is None or int(m.group(2)) >= n_runs:
                    continue
                i, kind = int(m.group(2)), m.group(3)
                if not resume:
                    os.unlink(entry.path)
                elif kind == ".json":  # a record: is the run whole?
                    try:
                        record = verified_record(entry.path)
                        nc = run_path(out, c, i)
                        if not nc.is_file() or file_sha256(nc) != record["sha256"]:
                            raise DamagedRun("its run file is missing or not the one recorded")
                        done += 1
                    except DamagedRun:
                        damaged.append(f"{c} {i}")
                        run_path(out, c, i).unlink(missing_ok=True)
                        os.unlink(entry.path)
    if damaged:
        _log.warning(
            "%d damaged run(s) in %s are computed again: %s%s",
            len(damaged),
            out,
            ", ".join(damaged[:10]),
            " ..." if len(damaged) > 10 else "",
        )
    return done


def run_file_name(label: str = "run") -> re.Pattern[str]:
    """The names of a run's files in a controller's folder: ``<label>_<i>.nc``, ``.json``,
    ``.error.json``; the groups are the label, the index and the kind."""
    return re.compile(rf"^({re.escape(label)})_(\d+)(\.nc|\.json|\.error\.json)$")


_FILE = run_file_name()


# ------------------------------------------------------------------ older folders


def legacy_experiment(campaign: Campaign) -> Experiment | None:
    """The experiment of a format-1 folder, loaded again from its registered example."""
    from ._loader import load_experiment

    if campaign.source is None:
        return None
    try:
        return load_experiment(campaign.source["spec"], campaign.source["parameters"])
    except (ValueError, TypeError):
        return None


def record_of_file(path: Path, experiment: Experiment | None) -> dict[str, Any]:
    """The record of a run file that has none (a folder of snmpc 0.1): its figures, its
    timing sums, its violating steps and its plant's parameters."""
    from .._simulate import run_summary

    run = read_run(path)
    metrics = experiment.metrics_of(run) if experiment is not None else run_summary(run)
    record = {
        "metrics": {k: finite_or_none(v) for k, v in metrics.items()},
        "timing_sums": timing_sums(run),
        "violating_steps": violating_steps(run),
    }
    if "w_true" in run:
        record["w_true"] = np.asarray(run["w_true"].values, dtype=float).tolist()
    return record


def plant_names(campaign: Campaign) -> list[str]:
    """The names of the uncertain parameters of the campaign's plants, in their order.

    From the stored experiment (its problem), else from the first run file of a folder
    of snmpc 0.1 whose experiment is unknown; empty when neither says.
    """
    problem = campaign.experiment.get("problem")
    if isinstance(problem, dict) and isinstance(problem.get("parameters"), dict):
        return [str(k) for k in problem["parameters"]]
    if campaign.format == FORMAT:
        return []
    for c in campaign.controllers:
        folder = campaign.out / RUNS_DIR / c
        files = folder.glob(f"{campaign.label}_*.nc") if folder.is_dir() else iter(())
        first = min(files, default=None)
        if first is not None:
            try:
                return [str(p) for p in read_run(first)["parameter"].values]
            except (DamagedRun, KeyError, ValueError):
                return []
    return []


def stored_plants(campaign: Campaign) -> Callable[[int], np.ndarray] | None:
    """The true parameters of run ``i`` of a folder whose records do not hold them.

    Records written before they carried the plant's parameters are completed from the
    study, loaded again by its registered name when it still draws the plants the folder
    recorded (the digest of its plants' draws, ``plants_draws``): those draws fix every
    run's plant. A study file is not executed for this, and a study whose plants changed
    gives nothing: the parameters stay unknown rather than wrong.
    """
    from ._loader import load_experiment, registered_experiments

    source = campaign.source or {}
    spec, digest = source.get("spec"), campaign.experiment.get("plants_draws")
    if campaign.format != FORMAT or digest is None or spec not in registered_experiments():
        return None
    try:
        experiment = load_experiment(spec, source.get("parameters", {}))
    except (ValueError, TypeError, ImportError, OSError):
        return None
    same = experiment.to_dict().get("plants_draws") == digest
    if not same or list(experiment.problem.parameters) != plant_names(campaign):
        return None
    return lambda index: experiment.plant_parameters(index, campaign.seed)


def bare_presentation(stored: dict[tuple[str, int], dict[str, Any]]) -> dict[str, Any]:
    """What can be shown of runs whose experiment is unknown: the built-in figures."""
    from .._simulate import run_summary

    first = next((f["run"] for f in stored.values() if f["run"] is not None), None)
    constraints: list[str] = []
    if first is not None:
        try:
            run = read_run(first)
            constraints = [str(c) for c in run["constraint"].values]
            keys = list(run_summary(run))
        except (DamagedRun, KeyError, ValueError):
            keys = []
    metrics = [{"name": "closed_loop_cost", "label": "Closed-loop cost", "unit": ""}]
    metrics += [
        {"name": f"min_margin_{c}", "label": f"Smallest margin of {c}", "unit": ""}
        for c in constraints
    ]
    out: dict[str, Any] = {"constraints": constraints, "metrics": metrics}
    if first is not None and keys:
        out["figures"] = keys
    return out
