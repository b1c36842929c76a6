"""Training: the train config (:mod:`.config`), its objects (:mod:`.setup`), the loop behind
``stigmax train`` (:mod:`.loop`), run directories and the policies in them (:mod:`.runs`),
checkpoints (:mod:`.checkpoint`), logs (:mod:`.runlog`) and seeds as a batch (:mod:`.seeds`)."""

from stigmax.training.config import (
    CHECKPOINT_DIR,
    CONFIG_FILE,
    RunConfig,
    apply_overrides,
    default_config,
    load_config,
)
from stigmax.training.loop import make_policy_evaluator, train
from stigmax.training.runs import is_run_dir, load_policy, load_run, make_policy
from stigmax.training.seeds import parse_seeds, train_seeds
from stigmax.training.setup import Phase, Setup, build, transfer

__all__ = [
    "CHECKPOINT_DIR",
    "CONFIG_FILE",
    "Phase",
    "RunConfig",
    "Setup",
    "apply_overrides",
    "build",
    "default_config",
    "is_run_dir",
    "load_config",
    "load_policy",
    "load_run",
    "make_policy",
    "make_policy_evaluator",
    "parse_seeds",
    "train",
    "train_seeds",
    "transfer",
]
