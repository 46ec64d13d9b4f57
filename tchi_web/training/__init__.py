"""Palpation training on the Virtual Haptic Back (layer 3, beside the devices; no viser).

- `adaptive`: the psychometric model, the staircase, QUEST+, the test's fixed set, the Weber
  fraction and its uncertainty;
- `session`: `TrainingSession`, its trials, feedback and score;
- `store`: the results store (SQLite by default, PostgreSQL for a lab);
- `student`: a simulated student for tests, demos and the benchmark.
"""

from tchi_web.training.adaptive import (
    CHANCE,
    CRITERION,
    METHODS,
    TEST_DIFFERENCES,
    Estimate,
    FixedSet,
    QuestPlus,
    Staircase,
    localisation_probability,
    posterior_estimate,
)
from tchi_web.training.session import (
    KINDS,
    Feedback,
    SessionResult,
    TrainingSession,
    Trial,
    TrialResult,
)
from tchi_web.training.store import Store, StoreError, open_store
from tchi_web.training.student import SimulatedStudent, run_course

__all__ = [
    "CHANCE",
    "CRITERION",
    "KINDS",
    "METHODS",
    "TEST_DIFFERENCES",
    "Estimate",
    "Feedback",
    "FixedSet",
    "QuestPlus",
    "SessionResult",
    "SimulatedStudent",
    "Staircase",
    "Store",
    "StoreError",
    "TrainingSession",
    "Trial",
    "TrialResult",
    "localisation_probability",
    "open_store",
    "posterior_estimate",
    "run_course",
]
