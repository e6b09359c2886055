"""Data stage: the synthetic feature cache, grain loaders (later: datasets, importers, augmentation)."""
