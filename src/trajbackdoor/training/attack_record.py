"""What a run was trained on, recorded in the run folder: the data's identity and its attack setting.

Why: evaluating a backdoor needs the setting of the poisoned training data (trigger, TAR, their
parameters, the plausibility limits, DAD's mined profile). Read from the training dataset at the absolute
path in ``config.yaml``, a committed run, or one copied to another machine, could not be evaluated
without that exact folder. ``attack.json`` (:data:`ATTACK_FILE`), written when the run starts, makes the
run self-describing::

    format_version   1
    dataset          path, kind, n_samples, fingerprint (its content identity), base, base_fingerprint
    attack           the poisoned dataset's ``attack`` entry as recorded (trigger, TAR, parameters, ratio,
                     seed, splits, per-split counts, limits, ...); null for clean training data
    trigger_state    what the trigger learned from the data (DAD's speed profile), as lists

:func:`training_attack_setting` reads it back as an :class:`~trajbackdoor.attack.setting.AttackSetting`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from trajbackdoor.attack.setting import AttackSetting, recorded_attack, resolve_setting
from trajbackdoor.core.errors import ConfigError, ModelError
from trajbackdoor.core.io import write_json
from trajbackdoor.data.dataset import REMOVED_ROWS, Dataset

ATTACK_FILE = "attack.json"
FORMAT_VERSION = 1
#: extras larger than this are not a trigger's learned state (DAD's profile is a few values)
_MAX_STATE_VALUES = 10_000


def training_data_record(dataset: Dataset) -> dict[str, Any]:
    """The payload of ``attack.json`` for a run trained on ``dataset``."""
    base = dataset.base
    state = {
        name: np.asarray(value).tolist()
        for name, value in sorted(dataset.extras.items())
        if name != REMOVED_ROWS and np.size(value) <= _MAX_STATE_VALUES
    }
    return {
        "format_version": FORMAT_VERSION,
        "dataset": {
            "path": str(Path(dataset.path).resolve()),
            "kind": dataset.info.get("kind"),
            "n_samples": len(dataset),
            "fingerprint": dataset.fingerprint,
            "base": dataset.info.get("base"),
            "base_fingerprint": base.fingerprint if base is not None else None,
        },
        "attack": recorded_attack(dataset),
        "trigger_state": state,
    }


def record_training_data(run_dir: str | Path, dataset: Dataset) -> Path:
    """Write ``attack.json`` into ``run_dir`` (atomically); returns its path."""
    path = Path(run_dir) / ATTACK_FILE
    write_json(path, training_data_record(dataset))
    return path


def read_training_data_record(run_dir: str | Path) -> dict[str, Any] | None:
    """The run's ``attack.json`` (None for a run written before it existed); a corrupt one is a ModelError."""
    import json

    path = Path(run_dir) / ATTACK_FILE
    if not path.exists():
        return None
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelError(f"{path}: unreadable ({exc})") from exc
    if not isinstance(record, dict) or record.get("format_version") != FORMAT_VERSION:
        raise ModelError(f"{path}: not an attack record of format {FORMAT_VERSION}")
    attack, state = record.get("attack"), record.get("trigger_state", {})
    if attack is not None and not (isinstance(attack, dict) and "trigger" in attack and "response" in attack):
        raise ModelError(f"{path}: field 'attack' is {attack!r}, expected null or an object with trigger and response")
    if not isinstance(state, dict):
        raise ModelError(f"{path}: field 'trigger_state' is {state!r}, expected an object")
    return record


def training_attack_setting(run_dir: str | Path) -> AttackSetting | None:
    """The attack setting of the data ``run_dir`` was trained on, from the run folder alone; None for clean data.

    Needs no dataset: a run moved to another machine answers the same. A run written before
    ``attack.json`` existed raises :class:`ModelError` (its setting is in its training data: see
    :func:`trajbackdoor.attack.setting.setting_of_run`).
    """
    record = read_training_data_record(run_dir)
    path = Path(run_dir) / ATTACK_FILE
    if record is None:
        raise ModelError(
            f"{path}: missing (the run was trained before runs recorded their data's attack setting); "
            "read it from the training data instead"
        )
    attack, state, where = _recorded(record, run_dir)
    if attack is None:
        return None
    return resolve_setting(attack, where, trigger_state=state)


def _recorded(record: dict[str, Any], run_dir: str | Path) -> tuple[dict[str, Any] | None, dict[str, Any], str]:
    """A read ``attack.json``'s attack entry, the trigger's state as arrays, and where it was read."""
    state = {name: np.asarray(value) for name, value in record.get("trigger_state", {}).items()}
    where = f"{record.get('dataset', {}).get('path', '?')} (recorded in {Path(run_dir) / ATTACK_FILE})"
    return record["attack"], state, where


def training_attack(
    run_dir: str | Path, training_data: str | Path | None = None
) -> tuple[dict[str, Any] | None, dict[str, Any], str]:
    """The ``attack`` entry the run's training data records (None: clean), the trigger's state, and where it was read.

    From ``training_data`` when given (a dataset moved or copied elsewhere: re-pointed by the user; it
    must be the data the run recorded, by fingerprint), else the run's ``attack.json``, else (a run
    written before runs recorded it) the training dataset at the path of its ``config.yaml``: a clear
    :class:`ConfigError` when that folder is not on this machine.
    """
    from trajbackdoor.data.dataset import load_dataset
    from trajbackdoor.training.config import read_config

    record = read_training_data_record(run_dir)
    if training_data is not None:
        data = load_dataset(training_data)
        recorded = (record or {}).get("dataset", {}).get("fingerprint")
        if recorded is not None and recorded != data.fingerprint:
            raise ConfigError(
                f"--training-data {training_data}: not the data {Path(run_dir) / ATTACK_FILE} records "
                f"({record['dataset'].get('path') if record else '?'}): fingerprints differ"
            )
        return recorded_attack(data), dict(data.extras), str(data.path)
    if record is not None:
        return _recorded(record, run_dir)
    path = Path(read_config(run_dir).data)
    if not path.exists():
        raise ConfigError(
            f"{Path(run_dir) / 'config.yaml'}: field 'data' is {str(path)!r}, not on this machine, and the run has no "
            f"{ATTACK_FILE} (it was trained before runs recorded their data's attack setting); give the training "
            "data with --training-data DIR"
        )
    data = load_dataset(path)
    return recorded_attack(data), dict(data.extras), str(data.path)


__all__ = [
    "ATTACK_FILE",
    "read_training_data_record",
    "record_training_data",
    "training_attack",
    "training_attack_setting",
    "training_data_record",
]
