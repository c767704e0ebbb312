"""Backdoor attacks: triggers, trigger-activated responses, plausibility checks and poisoning.

Registries by name: :data:`TRIGGERS` and :data:`RESPONSES`. The entry points are
:func:`poison_dataset` (write a poisoned overlay of a split) and :func:`make_triggered`
(triggered copies of given rows, in memory, for evaluation).
"""

from __future__ import annotations

from trajbackdoor.attack.plausibility import Limits, PlausibilityReport, check_response, check_trigger
from trajbackdoor.attack.poison import TriggeredSet, make_triggered, poison_dataset
from trajbackdoor.attack.responses import RESPONSES, Response, make_response
from trajbackdoor.attack.triggers import TRIGGERS, Trigger, make_trigger

__all__ = [
    "RESPONSES",
    "TRIGGERS",
    "Limits",
    "PlausibilityReport",
    "Response",
    "Trigger",
    "TriggeredSet",
    "check_response",
    "check_trigger",
    "make_response",
    "make_trigger",
    "make_triggered",
    "poison_dataset",
]
