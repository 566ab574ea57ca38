"""exaug: geometric experience augmentation for robot navigation datasets."""

__version__ = "0.1.0"
