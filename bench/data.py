"""Data benchmarks in one go: SUMO simulate + convert, ScenarioNet import, nuScenes/AV2 import.

Runs ``bench/data_sumo.py``, ``bench/data_scenarionet.py`` and ``bench/data_real.py`` one after the
other (each in its own process, so one's caches do not flatter the next) and prints their figures.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

SCRIPTS = ("data_sumo.py", "data_scenarionet.py", "data_real.py")


def main() -> None:
    here = Path(__file__).resolve().parent
    for script in SCRIPTS:
        print(f"==> {script}", flush=True)
        subprocess.run([sys.executable, str(here / script)], check=True)


if __name__ == "__main__":
    main()
