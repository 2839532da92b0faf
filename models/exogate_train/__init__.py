"""exogate-train: training pipeline for exogate's uncertainty estimators (see models/README.md)."""

__version__ = "0.1.0"

ARCHITECTURES = ("ensemble-gait-phase", "ensemble-synthetic", "ae-lof", "gan", "baseline-lof")
