"""Every defense against one backdoored run: detection, effect and cost, as one leaderboard (table + figure).

    .venv/bin/python bench/defense_leaderboard.py --data POISONED --run RUN --out OUT [--only LABEL ...]
        [--variants] [--threads 1]

Runs the leaderboard's plans (``trajbackdoor.defenses.leaderboard.PLANS``: the paper's off-road check,
masking and clustering, and counterfactual removal, the social-attention filter, spectral signatures
and activation clustering, both retrained without what they flag, and fine-pruning), each into
``OUT/<label>`` (``trajbackdoor defend``'s output, + ``retrain.json`` where retrained), and writes
``OUT/leaderboard.csv``, ``OUT/leaderboard.md`` and ``OUT/defense_leaderboard.png``. ``--variants``
adds the other scores of counterfactual removal and spectral signatures (no retraining). Timing:
seconds are wall time on this machine; on the shared 2 cores run with one thread and say what else ran.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import torch

from trajbackdoor.data.dataset import load_dataset
from trajbackdoor.defenses.leaderboard import PLANS, Plan, run_leaderboard
from trajbackdoor.report.leaderboard import leaderboard_markdown, normalise

VARIANTS: tuple[Plan, ...] = (
    Plan("counterfactual-relevance", "counterfactual", {"score": "relevance"}),
    Plan("counterfactual-naive", "counterfactual", {"score": "naive"}),
    Plan("spectral-global-median", "spectral", {"centre": "global-median"}),
    Plan("spectral-one-class", "spectral", {"pseudo_classes": 1}),
)


def fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return f"{value:.3f}" if isinstance(value, float) else str(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--run", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--only", nargs="*", default=None, help="labels of the plans to run")
    parser.add_argument("--variants", action="store_true", help="also the other counterfactual and spectral scores")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    plans = [*PLANS, *(VARIANTS if args.variants else ())]
    if args.only:
        plans = [plan for plan in plans if plan.label in args.only]

    def show(label: str, row: dict[str, Any]) -> None:
        cells = [f"{key}={fmt(row.get(key))}" for key in ("auroc", "asr_2m_moved_after", "clean_minADE_1_rise")]
        print(
            f"{label}: {'  '.join(cells)}  calls={fmt(row.get('model_calls'))}  s={fmt(row.get('seconds'))}", flush=True
        )

    table = run_leaderboard(load_dataset(args.data), args.run, args.out, plans, progress=show)
    text = leaderboard_markdown(normalise(table), args.out, ".")
    (args.out / "leaderboard.md").write_text(text)
    print(text)


if __name__ == "__main__":
    main()
