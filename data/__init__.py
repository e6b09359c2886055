"""Data stage: datasets (format v1), importers, the PyBullet scene generator, augmentation, feature caches and their loaders."""
