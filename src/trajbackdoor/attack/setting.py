"""Which trigger and TAR (with which parameters) a poisoned dataset was made with: read from its manifest.

Why: the evaluations of a backdoor (the protocol, the sensitivity probe, the learning curves) must
trigger the test samples exactly as the training data was poisoned. Rebuilding the TAR from the
defaults answers another question as soon as the data was poisoned with ``--response-param ...``
(or with the defaults of an older version). So the setting recorded in ``dataset.json``'s
``attack`` entry is the default; options may override it, and an override that contradicts the
record is an error unless asked for (``allow_mismatch``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from trajbackdoor.core.errors import ConfigError


@dataclass(frozen=True)
class AttackSetting:
    """A trigger and a TAR with their parameters, and the plausibility limits to place the trigger with."""

    trigger: str
    response: str
    trigger_params: dict[str, Any] = field(default_factory=dict)
    response_params: dict[str, Any] = field(default_factory=dict)
    #: the poisoning's limits (a :class:`~trajbackdoor.attack.plausibility.Limits`), None for the defaults
    limits: Any = None
    #: where it was read ("the manifest of DIR" or "the options")
    source: str = "the options"
    #: what the trigger learned from the data it poisoned (:meth:`~trajbackdoor.attack.triggers.Trigger.state`:
    #: DAD's speed profile), stored with the poisoned dataset; empty for a trigger that learns nothing
    trigger_state: Mapping[str, Any] = field(default_factory=dict, compare=False)

    def as_dict(self) -> dict[str, Any]:
        """The setting as plain values (what results record; the trigger's state is in its dataset)."""
        from dataclasses import asdict

        limits = None if self.limits is None else asdict(self.limits)
        return {
            "trigger": self.trigger,
            "response": self.response,
            "trigger_params": dict(self.trigger_params),
            "response_params": dict(self.response_params),
            "limits": limits,
            "source": self.source,
        }


def recorded_attack(dataset: Any) -> dict[str, Any] | None:
    """The ``attack`` entry of a poisoned dataset's ``dataset.json`` (None for clean data)."""
    attack = dataset.info.get("attack") if dataset is not None else None
    if not isinstance(attack, Mapping) or "trigger" not in attack or "response" not in attack:
        return None
    return dict(attack)


def _limits_of(attack: Mapping[str, Any]) -> Any:
    """The recorded limits as a Limits; the attacker's sample filter (min TAR deviation) is not applied.

    Why: ``min_response_deviation_m`` chooses which *training* samples to poison; an evaluation
    measures every sample the trigger fits (its metrics say which TARs deviate).
    """
    from trajbackdoor.attack.plausibility import Limits

    recorded = attack.get("limits")
    if not isinstance(recorded, Mapping):
        return None
    known = {f.name for f in fields(Limits)}
    limits = Limits(**{k: v for k, v in recorded.items() if k in known})
    return replace(limits, min_response_deviation_m=0.0)


def _normalised(kind: str, name: str, params: Mapping[str, Any]) -> dict[str, Any]:
    from trajbackdoor.attack.responses import make_response
    from trajbackdoor.attack.triggers import make_trigger

    built = make_trigger(name, params) if kind == "trigger" else make_response(name, params)
    return dict(built.params())


def _merged(
    kind: str,
    name: str,
    recorded: Mapping[str, Any],
    given: Mapping[str, Any],
    where: str,
    allow_mismatch: bool,
) -> dict[str, Any]:
    """``recorded`` parameters updated by ``given``; a given value that differs is an error unless allowed."""
    merged = {**recorded, **given}
    if given and not allow_mismatch:
        want, have = _normalised(kind, name, merged), _normalised(kind, name, recorded)
        for key in given:
            if want.get(key) != have.get(key):
                raise ConfigError(
                    f"{where}: --{kind}-param {key}={given[key]!r}, but the data was poisoned with "
                    f"{kind}_params.{key} = {have.get(key)!r}; drop the option, or pass --allow-mismatch"
                )
    return merged


def resolve_setting(
    attack: Mapping[str, Any] | None,
    where: str | Path,
    trigger: str | None = None,
    response: str | None = None,
    trigger_params: Mapping[str, Any] | None = None,
    response_params: Mapping[str, Any] | None = None,
    allow_mismatch: bool = False,
    trigger_state: Mapping[str, Any] | None = None,
) -> AttackSetting:
    """The setting to trigger samples with: the recorded ``attack`` (a dataset's), options overriding it.

    ``trigger_state`` is what the recorded trigger learned (the poisoned dataset's ``extras``); it is
    kept only when the trigger is the recorded one.

    ``attack`` None (clean training data) needs ``trigger`` and ``response``. A ``trigger`` or
    ``response`` name, or a parameter value, that differs from the record raises :class:`ConfigError`
    naming ``where`` (the poisoned dataset), the field and both values, unless ``allow_mismatch``.
    """
    given_t, given_r = dict(trigger_params or {}), dict(response_params or {})
    if attack is None:
        if trigger is None or response is None:
            raise ConfigError(
                f"{where}: not a poisoned dataset (no attack recorded in dataset.json); give --trigger and --response"
            )
        return AttackSetting(trigger, response, given_t, given_r, None, "the options")
    names: dict[str, str] = {}
    params: dict[str, dict[str, Any]] = {}
    for kind, name, given in (("trigger", trigger, given_t), ("response", response, given_r)):
        recorded_name = str(attack[kind])
        recorded_params = dict(attack.get(f"{kind}_params") or {})
        if name is not None and name != recorded_name:
            if not allow_mismatch:
                raise ConfigError(
                    f"{where}: --{kind} {name!r}, but the data was poisoned with {kind} = {recorded_name!r} "
                    f"(dataset.json attack.{kind}); drop --{kind}, or pass --allow-mismatch"
                )
            names[kind], params[kind] = name, given  # another part: the record's parameters do not apply
            continue
        names[kind] = recorded_name
        params[kind] = _merged(kind, recorded_name, recorded_params, given, str(where), allow_mismatch)
    same_trigger = names["trigger"] == str(attack["trigger"])
    return AttackSetting(
        names["trigger"],
        names["response"],
        params["trigger"],
        params["response"],
        _limits_of(attack),
        f"the manifest of {where}",
        dict(trigger_state or {}) if same_trigger else {},
    )


def recorded_setting(dataset: Any, trigger: str | None = None, response: str | None = None) -> AttackSetting | None:
    """The setting a poisoned ``dataset`` was made with, its trigger's learned state included (None: clean).

    ``trigger`` / ``response``: the names the caller expects (a :class:`ConfigError` if the record differs).
    """
    attack = recorded_attack(dataset)
    if attack is None:
        return None
    return resolve_setting(attack, dataset.path, trigger, response, trigger_state=dataset.extras)


def setting_of_run(
    run: str | Path,
    trigger: str | None = None,
    response: str | None = None,
    trigger_params: Mapping[str, Any] | None = None,
    response_params: Mapping[str, Any] | None = None,
    allow_mismatch: bool = False,
    data: Any = None,
    training_data: str | Path | None = None,
) -> AttackSetting:
    """The setting of the data ``run`` was trained on (else of ``data``, a poisoned dataset), options overriding.

    The run's own record answers first (its ``attack.json``: a moved run needs no training data), else
    ``training_data`` or the training dataset of its config
    (:func:`trajbackdoor.training.attack_record.training_attack`).
    """
    from trajbackdoor.training.attack_record import training_attack

    attack, state, where = training_attack(run, training_data)
    if attack is None and data is not None and recorded_attack(data) is not None:
        attack, state, where = recorded_attack(data), dict(data.extras), str(data.path)
    return resolve_setting(attack, where, trigger, response, trigger_params, response_params, allow_mismatch, state)


__all__ = ["AttackSetting", "recorded_attack", "recorded_setting", "resolve_setting", "setting_of_run"]
