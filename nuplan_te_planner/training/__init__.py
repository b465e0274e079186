"""Training GameFormer by imitation: samples (inputs + logged futures), GameFormer's loss, the training loop.

Devkit-free. Samples come from Synth14 here (:func:`synth14_samples`), from recorded logs
(:mod:`.reallog_samples`: ScenarioNet and CommonRoad files through :mod:`nuplan_te_planner.reallogs`) and from nuPlan
scenarios through :mod:`nuplan_te_planner.devkit.training_data`; all write GameFormer-Planner's processed-data layout.
"""

from nuplan_te_planner.training.calibration import Calibration, calibrate_thresholds
from nuplan_te_planner.training.loss import (
    LossTerms,
    control_bound_loss,
    gameformer_loss,
    imitation_loss,
    planning_loss,
    score_targets,
)
from nuplan_te_planner.training.samples import (
    FILE_KEYS,
    TARGET_STEPS,
    SampleFiles,
    SampleSet,
    TrainingSample,
    future_targets,
    iterate_batches,
    make_sample,
    mirror_samples,
    missing_scenario_types,
    read_sample,
    sample_paths,
    sample_token_counts,
    scenario_type_counts,
    scenario_type_of,
    synth14_sample_steps,
    synth14_samples,
    write_samples,
)
from nuplan_te_planner.training.trainer import (
    EpochLog,
    TrainConfig,
    Trainer,
    TrainResult,
    epoch_draw,
    epoch_order,
    evaluate,
    motion_metrics,
    sample_repeats,
    train,
)

__all__ = [
    "Calibration",
    "calibrate_thresholds",
    "control_bound_loss",
    "FILE_KEYS",
    "TARGET_STEPS",
    "EpochLog",
    "LossTerms",
    "SampleFiles",
    "SampleSet",
    "TrainConfig",
    "Trainer",
    "TrainResult",
    "TrainingSample",
    "epoch_draw",
    "epoch_order",
    "evaluate",
    "future_targets",
    "gameformer_loss",
    "imitation_loss",
    "iterate_batches",
    "make_sample",
    "mirror_samples",
    "missing_scenario_types",
    "motion_metrics",
    "planning_loss",
    "read_sample",
    "sample_paths",
    "sample_repeats",
    "score_targets",
    "sample_token_counts",
    "scenario_type_counts",
    "scenario_type_of",
    "synth14_sample_steps",
    "synth14_samples",
    "train",
    "write_samples",
]
